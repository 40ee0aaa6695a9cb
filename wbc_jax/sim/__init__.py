"""Simulation: the plant (MJX or MuJoCo Warp), its sensors, and closed-loop rollouts.

* :mod:`~wbc_jax.sim.plant`: :class:`Plant` (:func:`make_plant`), its data, ground-truth contact
  wrenches, the MuJoCo Warp sizing and overflow flag;
* :mod:`~wbc_jax.sim.sensors`: what the controller sees (encoders and base state, F/T readings
  with noise, skin flags);
* :mod:`~wbc_jax.sim.loop`: :class:`LoopConfig` and :func:`rollout`, the plant and the
  whole-body controller (:class:`wbc_jax.control.Controller`) in one ``lax.scan``;
* :mod:`~wbc_jax.sim.recycle`: :func:`recycled_rollouts`, a queue of rollouts through a fixed
  batch of slots (a slot whose rollout has ended takes the next one inside the compiled loop);
* :mod:`~wbc_jax.sim.sweep`: the batched sweep engine (designs, resumable chunks on disk,
  devices and hosts; import the module).
"""

from wbc_jax.sim.plant import (PLANT_IMPLS, Plant, PlantImpl, contact_wrenches, feet_only_contacts,  # noqa: F401
                               make_plant, plant_data, plant_for_worlds, plant_impl, plant_overflow,
                               warp_unavailable)
from wbc_jax.sim.loop import (FAST_COMPILE_OPTIONS, PARK_HEIGHT, LoopConfig, RolloutProgram,  # noqa: F401
                              compile_and_run, rollout, rollout_program)
from wbc_jax.sim.recycle import recycled_rollouts  # noqa: F401
from wbc_jax.sim.sensors import SKIN_THRESHOLD_N, sense, skin_flags  # noqa: F401
