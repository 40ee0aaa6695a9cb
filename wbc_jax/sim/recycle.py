"""Recycled rollout slots: a queue of rollouts run through a fixed batch of slots.

A batched sweep that ``vmap``-s whole rollouts pays, in every control period, for every row of
the batch, including rollouts that have already ended (a fallen robot parked by a reducer's
``stops``). :func:`recycled_rollouts` runs ``N`` rollouts through ``slots`` live slots instead:
the slots step one control period at a time (``vmap``-ed over the slots, inside one compiled
``lax.while_loop``), and every ``swap_every`` periods each slot whose rollout has ended (it
reached its duration, or its reducer halted it) hands its result to the output and takes the
next rollout of the queue, from its initial state. No recompilation and no host round trip per
swap; the batch size is a throughput knob, independent of ``N``.

Each rollout's result is that of :func:`wbc_jax.sim.rollout` with the same arguments: a slot
runs the same :func:`~wbc_jax.sim.loop.rollout_program`, and an ended rollout is frozen (its
plant parked, its reduction no longer updated, as after a reducer's stop) until its slot is
swapped. Between ``swap_every`` boundaries an ended slot idles parked, so a larger
``swap_every`` trades idle slot-periods for fewer swaps (and fewer loop-condition reads by the
host on an accelerator). Slots left without a rollout at the end of the queue idle parked
until the last rollout ends.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from wbc_jax._precision import full_float32_matmuls
from wbc_jax.sim.loop import carry_acc, carry_with_acc, reducer_halted, rollout_program


@dataclasses.dataclass(frozen=True)
class _SlotReducer:
    """A rollout's reducer with the slot's ``ended`` flag: ``halted`` (the plant parked, the
    reduction frozen) once the rollout has ended."""

    inner: object
    stops = True

    def init(self):
        return dict(inner=self.inner.init(), ended=jnp.zeros((), bool))

    def update(self, a, log):
        return dict(a, inner=self.inner.update(a["inner"], log))

    def halted(self, a):
        return a["ended"]

    def finalize(self, a):
        return self.inner.finalize(a["inner"])


def _select(take, fresh, old):
    """Per slot (the leading axis): ``fresh`` where ``take``, else ``old``. Leaves without a
    slot axis (empty arrays of a plant's data, which a batched plant may keep unbatched) are
    kept as they are."""
    if old.size == 0 or old.ndim == 0 or old.shape[0] != take.shape[0]:
        return old
    return jnp.where(take.reshape((-1,) + (1,) * (old.ndim - 1)), fresh, old)


@full_float32_matmuls
def recycled_rollouts(make, P, idx, *, slots: int, swap_every: int = 1):
    """Traced: the results of ``N`` rollouts (``N = idx.shape[0]``) run through ``slots`` slots.

    ``make(p, i)`` -> the keyword arguments of :func:`wbc_jax.sim.rollout` for the rollout of
    parameter row ``p`` (a pytree of scalars, row ``i`` of ``P``) and index ``i`` (row ``i`` of
    ``idx``), ``reducer`` included (required: a slot keeps only the running reduction); it is
    called inside the compiled loop, so everything it builds from ``p`` is traced. Returns the
    pytree of ``reducer.finalize`` results, each leaf with a leading axis of ``N`` in the order
    of the rows. ``swap_every``: control periods between swaps (>= 1)."""
    n = int(idx.shape[0])
    if n < 1:
        raise ValueError("recycled_rollouts: no rollout to run (idx is empty)")
    slots, swap_every = int(slots), int(swap_every)
    if slots < 1 or swap_every < 1:
        raise ValueError(f"recycled_rollouts: slots and swap_every must be >= 1, got {slots} and {swap_every}")
    b = min(slots, n)

    def inputs(p, i):
        kw = dict(make(p, i))
        inner = kw.pop("reducer", None)
        if inner is None:
            raise ValueError("recycled_rollouts: make(p, i) must give a reducer (a slot keeps only its reduction)")
        return kw, inner

    def program(p, i):  # (traced in the slot functions that need the rollout itself: init and step)
        kw, inner = inputs(p, i)
        return rollout_program(**kw, reducer=_SlotReducer(inner)), inner

    def init_slot(p, i):
        return program(p, i)[0].init

    def step_slot(p, i, carry, k):
        prog, inner = program(p, i)
        carry, _ = prog.step(carry, k)
        acc = carry_acc(carry)
        ended = acc["ended"] | (k >= prog.n_iters - 1) | reducer_halted(inner, acc["inner"])
        return carry_with_acc(carry, dict(acc, ended=ended))

    def result_slot(p, i, carry):
        return inputs(p, i)[1].finalize(carry_acc(carry)["inner"])

    def rows(r):
        r = jnp.minimum(r, n - 1)
        return jax.tree_util.tree_map(lambda x: x[r], P), idx[r]

    def ended_of(carry):
        return carry_acc(carry)["ended"]

    row0 = jnp.arange(b, dtype=jnp.int32)
    carry0 = jax.vmap(init_slot)(*rows(row0))
    out0 = jax.tree_util.tree_map(lambda s: jnp.zeros((n,) + s.shape[1:], s.dtype),
                                  jax.eval_shape(lambda c: jax.vmap(result_slot)(*rows(row0), c), carry0))
    k0 = jnp.zeros(b, jnp.int32)
    state0 = (row0, k0, carry0, jnp.asarray(b, jnp.int32), out0)

    def period(_, st):
        row, k, carry = st
        carry = jax.vmap(step_slot)(*rows(row), carry, k)
        return row, k + 1, carry

    def body(state):
        row, k, carry, nxt, out = state
        row, k, carry = jax.lax.fori_loop(0, swap_every, period, (row, k, carry))
        live = row < n
        ended = live & ended_of(carry)
        res = jax.vmap(result_slot)(*rows(row), carry)
        dest = jnp.where(ended, row, n)  # n: dropped
        out = jax.tree_util.tree_map(lambda o, r: o.at[dest].set(r, mode="drop"), out, res)
        new_row = nxt + jnp.cumsum(ended, dtype=jnp.int32) - 1
        take = ended & (new_row < n)
        row = jnp.where(ended, jnp.where(take, new_row, n), row)
        nxt = jnp.minimum(nxt + jnp.sum(ended, dtype=jnp.int32), n)

        def refill(c):
            fresh = jax.vmap(init_slot)(*rows(row))
            return jax.tree_util.tree_map(lambda a, f: _select(take, f, a), c, fresh)

        carry = jax.lax.cond(jnp.any(take), refill, lambda c: c, carry)
        k = jnp.where(take, 0, k)
        return row, k, carry, nxt, out

    state = jax.lax.while_loop(lambda s: jnp.any(s[0] < n), body, state0)
    return state[4]
