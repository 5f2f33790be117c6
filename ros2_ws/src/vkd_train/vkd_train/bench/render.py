"""``vkd bench render``: frames/s of the fast renderer and of gymnasium's reference path,
both builtin envs, measured side by side in one run on the same trajectory states.

``--env ID`` (any other gymnasium id, which vkd renders with the env's own ``render()``): where a pixel
step's time goes, side by side on one seeded random-action trajectory: the env's step alone, step +
``render()`` (its full-size RGB frame), and step + the observation contract (:class:`vkd_env.envs.GymPixelEnv`:
render, grey, INTER_AREA to 84x84, stack). What a DAgger round or an evaluation of that task can gain from
a faster renderer is the gap between the first and the last."""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from vkd_env.render import FastRenderer, ReferenceRenderer

TARGET_RATIO = 20.0


def trajectory_states(env: str, n: int, seed: int) -> np.ndarray:
    """States from v1 trajectories under random actions (episodes reset with seed + k)."""
    import gymnasium as gym

    base = gym.make({"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1"}[env]).unwrapped
    rng = np.random.default_rng(seed)
    base.reset(seed=seed)
    out, t, k = [], 0, 0
    while len(out) < n:
        out.append(np.array(base.state, dtype=np.float64))
        _, _, terminated, _, _ = base.step(int(rng.integers(base.action_space.n)))
        t += 1
        if terminated or t >= 500:
            k, t = k + 1, 0
            base.reset(seed=seed + k)
    return np.array(out)


def _rate(fn, states: np.ndarray) -> float:
    fn(states[:8])  # warm-up (compiles/loads kernels, allocates)
    start = time.perf_counter()
    fn(states)
    return len(states) / (time.perf_counter() - start)


def measure(frames: int, seed: int, envs=("cartpole", "acrobot")) -> list[dict]:
    rows = []
    for env in envs:
        states = trajectory_states(env, frames, seed)
        fast, ref = FastRenderer(env), ReferenceRenderer(env)
        ref_fps = _rate(ref.frames, states)
        batch_fps = _rate(fast.frames, states)
        single_fps = _rate(lambda s: [fast.frame(x) for x in s], states)
        rows.append({"env": env, "frames": frames, "kernels": fast.kernels.name,
                     "reference_fps": ref_fps, "fast_fps": single_fps, "fast_batched_fps": batch_fps,
                     "ratio": single_fps / ref_fps, "ratio_batched": batch_fps / ref_fps,
                     "target_ratio": TARGET_RATIO})
    return rows


def measure_generic(env: str, steps: int, seed: int) -> dict:
    """Steps/s of one seeded random-action trajectory of ``env`` three ways (see the module docstring)."""
    import gymnasium as gym

    from vkd_env.envs import GymPixelEnv, _import_module_of

    def run_with(step_fn, reset_fn) -> float:
        rng = np.random.default_rng(seed)
        reset_fn(seed)
        k = 0
        start = time.perf_counter()
        for _ in range(steps):
            if step_fn(int(rng.integers(n))):
                k += 1
                reset_fn(seed + k)
        return steps / (time.perf_counter() - start)

    gym_id = _import_module_of(env)
    bare, drawn, pixel = gym.make(gym_id), gym.make(gym_id, render_mode="rgb_array"), GymPixelEnv(env)
    n = int(bare.action_space.n)
    try:
        def bare_step(a):
            _, _, te, tr, _ = bare.step(a)
            return te or tr

        def drawn_step(a):
            _, _, te, tr, _ = drawn.step(a)
            drawn.render()
            return te or tr

        def pixel_step(a):
            _, _, te, tr, _ = pixel.step(a)
            return te or tr

        rates = {"step": run_with(bare_step, lambda s: bare.reset(seed=s)),
                 "step_render": run_with(drawn_step, lambda s: (drawn.reset(seed=s), drawn.render())),
                 "step_contract": run_with(pixel_step, lambda s: pixel.reset(seed=s))}
        frame = drawn.render()
    finally:
        bare.close(), drawn.close(), pixel.close()
    return {"env": env, "steps": steps, "render_size": [int(frame.shape[1]), int(frame.shape[0])], **{
        f"{k}_per_s": v for k, v in rates.items()},
        "render_share": 1 - (1 / rates["step"]) / (1 / rates["step_contract"]),
        "contract_over_render_ms": 1e3 * (1 / rates["step_contract"] - 1 / rates["step_render"])}


def run(args: argparse.Namespace) -> int:
    from vkd_env.envs import _builtin, spec

    env = getattr(args, "env", None)
    if env is not None and _builtin(env) is None:
        spec(env)  # an unknown id, no rgb_array render, continuous actions: refused first
        r = measure_generic(env, args.frames, args.seed)
        if args.json:
            print(json.dumps(r, indent=2))
            return 0
        w, h = r["render_size"]
        print(f"{env}: {args.frames} random-action steps (seed {args.seed}), one after another, steps/s:")
        print(f"  env step alone               {r['step_per_s']:9.0f}/s")
        print(f"  step + render() ({w}x{h})   {r['step_render_per_s']:9.0f}/s")
        print(f"  step + observation contract  {r['step_contract_per_s']:9.0f}/s  (grey + resize + stack: "
              f"{r['contract_over_render_ms']:.2f} ms a step over the render)")
        print(f"rendering and the contract: {100 * r['render_share']:.0f} % of a pixel step")
        return 0
    rows = measure(args.frames, args.seed, ("cartpole", "acrobot") if env is None else (_builtin(env),))
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'env':9s} {'reference':>11s} {'fast':>11s} {'fast batched':>13s} {'ratio':>7s} {'batched':>8s}")
    for r in rows:
        print(f"{r['env']:9s} {r['reference_fps']:9.0f}/s {r['fast_fps']:9.0f}/s {r['fast_batched_fps']:11.0f}/s "
              f"{r['ratio']:6.1f}x {r['ratio_batched']:7.1f}x")
    ok = all(r["ratio"] >= TARGET_RATIO for r in rows)
    print(f"target: fast >= {TARGET_RATIO:.0f}x the reference, frame by frame: {'met' if ok else 'NOT met'} "
          f"(kernels: {rows[0]['kernels']}; {args.frames} frames per renderer and env)")
    return 0
