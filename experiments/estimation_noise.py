"""External-wrench and joint-torque estimation error under F/T sensor noise.

Random iCub states, random motor torques and random wrenches applied (``xfrc_applied``) on
both feet and both forearms are simulated with MuJoCo C (contacts off, so only the known
wrenches act); MuJoCo's own F/T sensors are read, Gaussian noise (and optionally a bias) is
added, and the wrenches and joint torques are estimated in one ``jit(vmap(...))`` call.

    python -m experiments.estimation_noise [--cases 1000] [--sigma-force 0.5] [--sigma-torque 0.02]
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wbc_jax._jsonfile import write_report

BODIES = ("l_foot", "r_foot", "l_forearm", "r_forearm")


def run(cases=1000, sigma_force=0.5, sigma_torque=0.02, wrench_scale=20.0, seed=0):
    jax.config.update("jax_enable_x64", True)
    import wbc_jax
    from wbc_jax import RobotState, estimation as E

    robot = wbc_jax.load_robot()
    m = robot.mj_model
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    rng = np.random.default_rng(seed)
    lo = np.where(m.jnt_limited[1:], m.jnt_range[1:, 0], -np.pi)
    hi = np.where(m.jnt_limited[1:], m.jnt_range[1:, 1], np.pi)
    bids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in BODIES]
    contacts = [E.Contact(b, tuple(m.body_ipos[i])) for b, i in zip(BODIES, bids)]
    d = mujoco.MjData(m)
    S, A, FT, W, TAU = [], [], [], [], []
    for _ in range(cases):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        s = RobotState(rng.normal(size=3), quat, rng.uniform(lo, hi), rng.normal(size=6), rng.normal(size=robot.n_joints))
        qpos, qvel = s.to_mujoco(robot)
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
        d.ctrl[:] = 5 * rng.normal(size=m.nu)
        w = wrench_scale * rng.normal(size=(len(BODIES), 6)) * np.array([1, 1, 1, 0.05, 0.05, 0.05])
        d.xfrc_applied[bids] = w
        mujoco.mj_forward(m, d)
        R = np.asarray(s.base_rotation)
        nudot = d.qacc.copy()
        nudot[3:6] = R @ nudot[3:6]
        S.append(s), A.append(nudot), FT.append(E.ft_from_mujoco(robot, d)), W.append(w)
        TAU.append((d.qfrc_actuator + d.qfrc_passive)[6:].copy())
    st = jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *S)
    acc, ft, W, TAU = jnp.asarray(np.stack(A)), np.stack(FT), np.stack(W), np.stack(TAU)
    sigma = np.array([sigma_force] * 3 + [sigma_torque] * 3)
    noisy = ft + sigma * rng.normal(size=ft.shape)

    @jax.jit
    def estimate(st, acc, ft):
        def one(x, a, f):
            est = E.estimate_external_wrenches(robot, x, a, f, contacts)
            return est.wrenches, E.estimate_joint_torques(robot, x, a, f, contacts)
        return jax.vmap(one)(st, acc, ft)

    clean_w, clean_tau = estimate(st, acc, jnp.asarray(ft))
    est_w, est_tau = estimate(st, acc, jnp.asarray(noisy))

    def stats(x):
        x = np.asarray(x)
        return dict(median=float(np.median(x)), p95=float(np.percentile(x, 95)), max=float(np.max(x)))

    ef = np.linalg.norm(np.asarray(est_w)[..., :3] - W[..., :3], axis=-1)
    et = np.linalg.norm(np.asarray(est_w)[..., 3:] - W[..., 3:], axis=-1)
    rel_f = ef / np.linalg.norm(W[..., :3], axis=-1)
    etau = np.abs(np.asarray(est_tau) - TAU)
    out = dict(
        cases=cases, sigma_force_N=sigma_force, sigma_torque_Nm=sigma_torque, contacts=list(BODIES),
        noiseless_max_relative_error=float(np.max(np.abs(np.asarray(clean_w) - W)) / np.max(np.abs(W))),
        noiseless_joint_torque_max_error_Nm=float(np.max(np.abs(np.asarray(clean_tau) - TAU))),
        force_error_N=stats(ef), torque_error_Nm=stats(et), force_relative_error=stats(rel_f),
        joint_torque_error_Nm=stats(etau),
        per_contact_force_error_median_N={b: float(np.median(ef[:, k])) for k, b in enumerate(BODIES)},
        jax=jax.__version__, device=jax.devices()[0].device_kind,
    )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--sigma-force", type=float, default=0.5, help="F/T force noise std, N")
    ap.add_argument("--sigma-torque", type=float, default=0.02, help="F/T torque noise std, Nm")
    ap.add_argument("--out", default="results/estimation_noise.json")
    a = ap.parse_args(argv)
    out = run(a.cases, a.sigma_force, a.sigma_torque)
    print(json.dumps(out, indent=2))
    write_report(a.out, out)


if __name__ == "__main__":
    main()
