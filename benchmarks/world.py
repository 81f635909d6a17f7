"""World speed: env build time, control step vs raw mj_step, ego frame vs a raw mujoco.Renderer.

Run: ``python benchmarks/world.py [--layout N] [--steps N] [--frames N] [--robosuite-control]``.
Prints one table; the ratios compare in one run on one machine, so machine noise mostly cancels.
Targets: a control step within 1.15x of the raw substeps, an ego frame within 1.2x of the raw
renderer.

The raw substeps of the "control step" row run on from the env's state with its last ctrl held, so
the uncontrolled arm sags (the hand drops 0.6 m within 100 steps) and the reference simulates
contacts the env, holding its pose, does not. The "vs replay" row instead replays the env's own
substeps (the same states, each chunk's recorded ctrl) from the same start, interleaved with the
env's runs: a stricter reference.
"""

from __future__ import annotations  # noqa: I001  (ovmm sets MUJOCO_GL before mujoco loads)

import argparse
import statistics
import time

from ovmm.world.camera import EGO_CAMERA, EGO_SIZE_PX  # importing ovmm sets the rendering backend
import mujoco
import numpy as np

from ovmm.world.env import ACTION_DIM, make_env
from ovmm.world.tasks import get_task



def three_pass_frame(renderer, data, camera, option) -> None:
    """RGB, depth and segmentation in MuJoCo's three separate passes (no culling): the raw cost."""
    renderer.update_scene(data, camera=camera, scene_option=option)
    renderer.render()
    renderer.enable_depth_rendering()
    renderer.render()
    renderer.disable_depth_rendering()
    renderer.enable_segmentation_rendering()
    renderer.render()
    renderer.disable_segmentation_rendering()

def _median_ms(fn, n: int, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t) / n * 1000)
    return statistics.median(times)


def _replay_ms(env, state: np.ndarray, action: np.ndarray, n: int, repeats: int = 5) -> tuple[float, float]:
    """Median ms per control step of ``n`` env steps from ``state``, and of raw mj_step replaying them."""
    m = env.mj_model
    chunks = []  # [ctrl, substeps]: what each physics call of the env's steps ran with
    step, step2 = mujoco.mj_step, mujoco.mj_step2

    def rec_step(m_, d_, nstep=1):
        chunks.append([d_.ctrl.copy(), nstep])
        step(m_, d_, nstep=nstep)

    def rec_step2(m_, d_):
        chunks.append([d_.ctrl.copy(), 1])
        step2(m_, d_)

    env.set_state(state)
    mujoco.mj_step, mujoco.mj_step2 = rec_step, rec_step2
    try:
        for _ in range(n):
            env.step(action)
    finally:
        mujoco.mj_step, mujoco.mj_step2 = step, step2
    merged = []  # the first chunk's mj_step2 and the mj_step after it share one ctrl
    for ctrl, k in chunks:
        if merged and np.array_equal(merged[-1][0], ctrl):
            merged[-1][1] += k
        else:
            merged.append([ctrl, k])
    raw = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    env_ms, raw_ms = [], []
    for _ in range(repeats):
        env.set_state(state)
        t = time.perf_counter()
        for _ in range(n):
            env.step(action)
        env_ms.append((time.perf_counter() - t) / n * 1000)
        mujoco.mj_setState(m, raw, state[:-1], spec)
        t = time.perf_counter()
        for ctrl, k in merged:
            raw.ctrl[:] = ctrl
            mujoco.mj_step(m, raw, nstep=k)
        raw_ms.append((time.perf_counter() - t) / n * 1000)
    return statistics.median(env_ms), statistics.median(raw_ms)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--layout", type=int, default=0)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--osc-updates", type=int, default=None)
    p.add_argument("--robosuite-control", action="store_true",
                   help="run robosuite's own controllers (fast_control=False)")
    args = p.parse_args(argv)

    t = time.perf_counter()
    kwargs = {} if args.osc_updates is None else {"osc_updates_per_step": args.osc_updates}
    kwargs["fast_control"] = not args.robosuite_control
    env = make_env(args.layout, 0, **kwargs)
    build_s = time.perf_counter() - t
    env.reset()
    task = get_task("close_drawer", env.kitchen)
    inst = task.sample(np.random.default_rng(0))
    task.apply(env, inst)
    env.set_base_pose(task.oracle_pose(task.target_fixture(inst)))
    m, d = env.mj_model, env.mj_data

    action = np.zeros(ACTION_DIM)
    state = env.get_state()
    step_ms = _median_ms(lambda: env.step(action), args.steps)
    env.set_state(state)
    raw = mujoco.MjData(m)
    mujoco.mj_setState(m, raw, state[:-1], mujoco.mjtState.mjSTATE_INTEGRATION)
    raw.ctrl[:] = d.ctrl
    n_sub = env.n_substeps
    raw_ms = _median_ms(lambda: mujoco.mj_step(m, raw, nstep=n_sub), args.steps)
    replay_ms, replay_raw_ms = _replay_ms(env, state, action, args.steps)

    env.render_ego()  # first frame creates the GL context
    frame_ms = _median_ms(env.render_ego, args.frames)
    r = mujoco.Renderer(m, EGO_SIZE_PX, EGO_SIZE_PX)
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[1] = 1

    def raw_frame():
        three_pass_frame(r, d, EGO_CAMERA, opt)

    raw_frame()
    raw_frame_ms = _median_ms(raw_frame, args.frames)
    r.close()
    env.close()

    path = "fast" if env.fast_control else "robosuite's"
    print(f"layout {args.layout}: {m.ngeom} geoms, {m.nbody} bodies, {n_sub} substeps per control step, "
          f"{env.osc_updates_per_step} OSC updates per step, {path} control path")
    print(f"{'measure':<34}{'ovmm':>10}{'raw':>10}{'ratio':>8}{'target':>8}")
    print(f"{'env build (s)':<34}{build_s:>10.2f}")
    print(f"{'control step (ms)':<34}{step_ms:>10.2f}{raw_ms:>10.2f}{step_ms / raw_ms:>8.2f}{'1.15':>8}")
    print(f"{'control step vs replay (ms)':<34}{replay_ms:>10.2f}{replay_raw_ms:>10.2f}"
          f"{replay_ms / replay_raw_ms:>8.2f}")
    print(f"{'ego RGB-D-seg frame (ms)':<34}{frame_ms:>10.1f}{raw_frame_ms:>10.1f}"
          f"{frame_ms / raw_frame_ms:>8.2f}{'1.20':>8}")


if __name__ == "__main__":
    main()
