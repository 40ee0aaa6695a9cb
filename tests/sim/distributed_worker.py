"""One process of a multi-process sweep on the CPU backend (tests/sim/test_sweep_engine.py):
``python -m tests.sim.distributed_worker PORT NPROC PID OUT [PAUSE_S]``. Two host devices per
process, ``jax.distributed`` over 127.0.0.1, the closed-form rollout of the engine's tests."""

import os
import sys

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"

import jax  # noqa: E402


def main(port, nproc, pid, out, pause=0.0):
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # barriers between CPU processes
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=nproc, process_id=pid)
    from tests.sim.test_sweep_engine import CHUNK, PARAMS, SIZE, ClosedForm, _design
    from wbc_jax.sim import sweep

    d = _design(size=SIZE)
    table = sweep.expand_table(d, PARAMS)
    done = sweep.run_chunks(d, table, out, lambda devs: ClosedForm(d, devs, tuple(PARAMS)), chunk=CHUNK, quiet=True,
                            log=lambda *a: None, pause_after_chunk=pause)
    print(f"process {pid}: {'consolidated' if done else 'done'}, {len(jax.local_devices())} local devices", flush=True)


if __name__ == "__main__":
    a = sys.argv[1:]
    main(int(a[0]), int(a[1]), int(a[2]), a[3], float(a[4]) if len(a) > 4 else 0.0)
