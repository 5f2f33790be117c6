"""Rollouts you can watch: ``vkd video`` (a policy's greedy episodes) and ``vkd bag video`` (one
recorded episode of a KD bag) as MP4 files written with OpenCV's ``VideoWriter``.

Every video frame is :func:`compose_frame`: on the left the full-size frame (``vkd video``: gymnasium's
own render of the state, 600x400 CartPole, 500x500 Acrobot; ``vkd bag video``: the step's 84x84 frame
upscaled, since bags hold no full-size frames), on the right the policy's input (the 4 stacked 84x84
frames, oldest first, upscaled x2 nearest-neighbour), and below a caption band: episode and step,
the action (index and name), the logits (with softmax bars, the chosen action marked) and the return
so far. One video frame per step, drawn before the step's action is applied.

``vkd video`` steps the env exactly as :func:`vkd_train.learn.evaluation.trace` does (a builtin: one
:class:`vkd_env.envs.PixelEnv` with the fast renderer; any other gymnasium id: one
:class:`vkd_env.envs.GymPixelEnv`, the env's own render; episode k seeded ``seed + k``, the env's own
observation stack, ``policy.logits``): the same seed gives the same frames and actions, and the same
actions as ``vkd evaluate``. The episodes are concatenated into one file. Action names
(:func:`vkd_env.envs.action_names`) and the default fps (:func:`vkd_env.envs.render_fps`) are the env's.

Codecs: ``.mp4`` is written with fourcc ``mp4v`` (then ``avc1`` if this OpenCV lacks it, with a
note), ``.avi`` with ``MJPG``. The file is written under a temporary name beside ``--out`` and renamed
when complete, so an interrupted run never leaves half a video at ``--out`` (an existing file there is
replaced).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from vkd_env.errors import VkdError

CODECS = {".mp4": ("mp4v", "avc1"), ".avi": ("MJPG",)}
BAND_H = 112  # the caption band under the panels: four text lines of LINE_H
LINE_H = 26
BAND_TOP = 6
GRID_SCALE = 2  # the policy input's 84x84 frames, upscaled nearest-neighbour
BAG_SCALE = 5  # a bag's 84x84 frame on the left: 420x420
BACKGROUND = (236, 236, 236)
INK = (20, 20, 20)
CHOSEN = (200, 30, 30)
FONT_SCALE = 0.55


# ----------------------------------------------------------------------------- pure drawing
def _cv2():
    import cv2

    return cv2


def layout(height: int, width: int) -> dict[str, tuple[int, int, int, int]]:
    """The regions (y0, y1, x0, x1) of a composed frame whose left panel is ``height`` x ``width``:
    ``full`` (the left panel), ``input`` (the policy's input, a square of side ``height``), ``band``
    and its text lines ``step`` (episode, step), ``action``, ``logits`` and ``info`` (return, note)."""
    total_w = width + height
    regions = {"full": (0, height, 0, width), "input": (0, height, width, total_w),
               "band": (height, height + BAND_H, 0, total_w)}
    for k, name in enumerate(("step", "action", "logits", "info")):
        y0 = height + BAND_TOP + k * LINE_H
        regions[name] = (y0, y0 + LINE_H, 0, total_w)
    return regions


def upscale(frame: np.ndarray, k: int) -> np.ndarray:
    """A grey uint8 [H, W] (or RGB [H, W, 3]) frame enlarged k times, nearest-neighbour (every pixel a k x k block)."""
    return np.repeat(np.repeat(np.asarray(frame, dtype=np.uint8), k, axis=0), k, axis=1)


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image, dtype=np.uint8)
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    raise ValueError(f"a frame is uint8 [H, W] (grey) or [H, W, 3] (RGB), got shape {image.shape}")


def _text(img: np.ndarray, text: str, x: int, y: int, color=INK, scale: float = FONT_SCALE) -> int:
    """Draw ``text`` with its baseline at y; returns the x just after it."""
    cv2 = _cv2()
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)
    return x + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]


def input_cells(side: int, frame_shape: tuple[int, int] = (84, 84)) -> list[tuple[int, int, int, int]]:
    """Where :func:`input_panel` draws the 4 stacked frames (oldest first): boxes (y0, y1, x0, x1) of
    GRID_SCALE-times-upscaled frames in a 2x2 grid, inside a ``side`` x ``side`` panel."""
    cell_h, cell_w = frame_shape[0] * GRID_SCALE, frame_shape[1] * GRID_SCALE
    gap = 8
    x0 = (side - 2 * cell_w - gap) // 2
    boxes = []
    for k in range(4):
        row, col = divmod(k, 2)
        y, x = 42 + row * (cell_h + 18), x0 + col * (cell_w + gap)
        boxes.append((y, y + cell_h, x, x + cell_w))
    return boxes


MAX_FULL_WIDTH = 4096  # a video frame's full-size render, upscaled, is at most this wide


def full_scale(height: int, frame_shape: tuple[int, int] = (84, 84)) -> int:
    """The smallest k for which a full frame ``height`` pixels tall, upscaled k times, leaves room for
    :func:`input_panel`'s 2x2 grid beside it (1 for the builtins' 400- and 500-pixel renders; 7 for a 64-pixel one)."""
    need = input_cells(0, frame_shape)[-1][1]  # the grid's bottom edge; it does not depend on the side
    return max(1, -(-need // max(1, int(height))))


def input_panel(obs: np.ndarray, side: int) -> np.ndarray:
    """The policy's input drawn in a ``side`` x ``side`` RGB square: a [4, 84, 84] stack as a 2x2 grid
    (:func:`input_cells`: oldest top left, newest bottom right), or one [84, 84] frame as large as it fits."""
    obs = np.asarray(obs, dtype=np.uint8)
    panel = np.empty((side, side, 3), np.uint8)
    panel[:] = BACKGROUND
    _text(panel, "policy input, 84x84 grey" + (f", {len(obs)} stacked, oldest first" if obs.ndim == 3 else ""),
          8, 18, scale=0.45)
    if obs.ndim == 2:
        k = max(1, (side - 32) // obs.shape[0])
        big = upscale(obs, k)
        y, x = 26, (side - big.shape[1]) // 2
        panel[y:y + big.shape[0], x:x + big.shape[1]] = big[:, :, None]
        return panel
    if obs.ndim != 3 or len(obs) != 4:
        raise ValueError(f"the policy input is [4, H, W] or [H, W], got shape {obs.shape}")
    cells = input_cells(side, obs.shape[1:])
    if min(min(box) for box in cells) < 0 or max(max(box[1], box[3]) for box in cells) > side:
        raise ValueError(f"a {side}x{side} panel is too small for the 2x2 grid of the policy input "
                         f"(the full frame must be at least {cells[-1][1]} pixels tall)")
    for k, (y0, y1, x0, x1) in enumerate(cells):
        _text(panel, "t" if k == 3 else f"t-{3 - k}", x0, y0 - 4, scale=0.4)
        panel[y0:y1, x0:x1] = upscale(obs[k], GRID_SCALE)[:, :, None]
    return panel


def compose_frame(full: np.ndarray, obs84: np.ndarray, step: int, action: int, logits, *, episode: int | None = None,
                  seed: int | None = None, ret: float | None = None, action_names=None, note: str = "") -> np.ndarray:
    """One video frame, RGB uint8 [H + BAND_H, W + H, 3] for a full frame of H x W (grey or RGB): the
    full frame unchanged at the left (:func:`layout`'s ``full``), :func:`input_panel` of ``obs84`` at
    the right, and the caption band (step, action, logits, return and ``note``) below."""
    full = _rgb(full)
    h, w = full.shape[:2]
    regions = layout(h, w)
    out = np.empty((h + BAND_H, w + h, 3), np.uint8)
    out[:] = BACKGROUND
    out[:h, :w] = full
    out[:h, w:] = input_panel(obs84, h)
    logits = np.asarray(logits, dtype=np.float64).ravel()
    names = list(action_names or [])
    base = {name: regions[name][0] + 19 for name in ("step", "action", "logits", "info")}
    head = f"step {int(step)}" if episode is None else f"episode {int(episode)}   step {int(step)}"
    _text(out, head + ("" if seed is None else f"   (seed {int(seed)})"), 10, base["step"])
    name = names[action] if 0 <= action < len(names) else ""
    name = "" if name == f"action {int(action)}" else name  # a generic name says nothing the index does not
    _text(out, f"action {int(action)}" + (f": {name}" if name else ""), 10, base["action"], CHOSEN)
    x = _text(out, "logits", 10, base["logits"])
    if len(logits):
        probs = np.exp(logits - logits.max())
        probs /= probs.sum()
        cv2 = _cv2()
        for i, (z, p) in enumerate(zip(logits, probs)):
            color = CHOSEN if i == action else INK
            x = _text(out, f"  {i}: {z:+.3f}", x + 6, base["logits"], color)
            bar_y = base["logits"] - 11
            cv2.rectangle(out, (x + 6, bar_y), (x + 6 + 60, bar_y + 10), INK, 1)
            cv2.rectangle(out, (x + 6, bar_y), (x + 6 + int(round(60 * p)), bar_y + 10), color, -1)
            x += 66
    info = "" if ret is None else f"return so far {ret:.1f}"
    _text(out, "   ".join(t for t in (info, note) if t), 10, base["info"])
    return out


# ----------------------------------------------------------------------------- writing
class VideoFile:
    """An MP4 (or AVI) being written: frames of one size, RGB in; renamed to ``path`` by ``close``.

    The output folder is checked (and a temporary file created in it) at once, so an unwritable
    ``--out`` is refused before any work; the codec is opened with the first frame's size."""

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if self.path.is_dir():
            raise VkdError(f"--out {self.path} is a folder", "pass a file name, e.g. --out ep.mp4")
        if suffix not in CODECS:
            raise VkdError(f"--out {self.path}: {suffix or 'no extension'} is not a video type vkd writes",
                           "name the file .mp4 (or .avi for MJPG)")
        if not (np.isfinite(fps) and 0 < fps <= 1000):
            raise VkdError(f"--fps {fps:g} is not a frame rate in (0, 1000]", "pass e.g. --fps 30")
        self.tmp = self.path.with_name(f".{self.path.stem}.partial{os.getpid()}{suffix}")
        try:
            with open(self.tmp, "wb"):
                pass
        except OSError as error:
            raise VkdError(f"cannot write --out {self.path}: {error.strerror or error}",
                           "pass --out in an existing folder you can write to") from None
        self.fps, self.codecs = float(fps), CODECS[suffix]
        self.writer, self.size, self.codec, self.frames = None, None, None, 0

    def _open(self, width: int, height: int) -> None:
        cv2 = _cv2()
        for codec in self.codecs:
            writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*codec), self.fps, (width, height))
            if writer.isOpened():
                if codec != self.codecs[0]:
                    print(f"note: this OpenCV ({cv2.__version__}) cannot write fourcc {self.codecs[0]}; "
                          f"writing {codec} instead", file=sys.stderr)
                self.writer, self.codec = writer, codec
                return
            writer.release()
        self.abort()
        raise VkdError(f"OpenCV {cv2.__version__} cannot write {self.path.suffix} video here (tried fourcc "
                       f"{', '.join(self.codecs)})", "use an OpenCV build with FFmpeg (opencv-python-headless from "
                       "requirements.txt has it), or pass --out NAME.avi (MJPG)")

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if self.writer is None:
            self._open(w, h)
            self.size = (w, h)
        elif (w, h) != self.size:
            raise ValueError(f"frame of {w}x{h} in a {self.size[0]}x{self.size[1]} video")
        self.writer.write(np.ascontiguousarray(rgb[:, :, ::-1]))  # OpenCV writes BGR
        self.frames += 1

    def close(self) -> None:
        if self.writer is None:
            self.abort()
            raise VkdError(f"no frames to write to {self.path}", "run at least one step")
        self.writer.release()
        self.writer = None
        if not self.tmp.is_file() or self.tmp.stat().st_size == 0:
            self.abort()
            raise VkdError(f"OpenCV wrote nothing to {self.path} (fourcc {self.codec})", "try --out NAME.avi (MJPG)")
        try:
            os.replace(self.tmp, self.path)
        except OSError as error:
            self.abort()
            raise VkdError(f"cannot write --out {self.path}: {error.strerror or error}",
                           "pass --out in a folder you can write to") from None

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> "VideoFile":
        return self

    def __exit__(self, kind, _value, _tb) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


# ----------------------------------------------------------------------------- vkd video
def env_arg(env_id: str) -> str:
    """The ``--env`` that names the task of a checkpoint's or bag's ``env_id``: a builtin's short name
    (``vkd/CartPolePixels-v0`` -> ``cartpole``), else the gymnasium id itself."""
    from vkd_env.envs import _builtin

    return _builtin(env_id) or env_id


def load_checked(path: str, env: str, teacher: str | None = None):
    """``load_policy`` for a video of ``env`` (a builtin or any gymnasium id :func:`vkd_env.envs.spec` accepts),
    refusing by name a checkpoint for another env and a head whose teacher is not there (before any teacher
    is loaded)."""
    from vkd_env.envs import spec
    from vkd_policy import checkpoint, load_policy, paths

    task = spec(env)  # an unknown id, no rgb_array render, continuous actions: refused here
    meta = checkpoint.load(path).metadata
    if meta["env_id"] != task.id:
        raise VkdError(f"{path} is a policy for {meta['env_id']}, not {task.id} (--env {env})",
                       f"pass --env {env_arg(meta['env_id'])}, or a checkpoint for {env}")
    if meta["head"] != "teacher" and teacher is None:
        named = meta.get("teacher")
        if not named:
            raise VkdError(f"{path} holds a distilled {meta['head']!r} head that names no teacher",
                           "pass --teacher PATH, the teacher it was distilled from")
        where = paths.repo_root() / named
        if not where.is_file():
            raise VkdError(f"{path} holds a distilled {meta['head']!r} head; its teacher {named} (named in the head, looked for "
                           f"at {where}) does not exist", "pass --teacher PATH, or set VKD_HOME to the checkout "
                           "that holds it")
    if teacher is not None and not Path(teacher).is_file():
        raise VkdError(f"--teacher {teacher} does not exist", "pass the teacher checkpoint the head was distilled from")
    return load_policy(path, teacher=teacher, expect_actions=task.n_actions)


def _video_env(env: str):
    """The env a video steps, as :func:`vkd_train.learn.evaluation.trace` steps it, rendering ``rgb_array``,
    and its step limit (a builtin: ``MAX_STEPS``; a gymnasium id: its own time limit, else ``NO_LIMIT_STEPS``)."""
    from vkd_env.envs import GymPixelEnv, PixelEnv, _builtin

    name = _builtin(env)
    pixel_env = (PixelEnv(name, renderer="fast", render_mode="rgb_array") if name is not None
                 else GymPixelEnv(env, render_mode="rgb_array"))
    return pixel_env, pixel_env.step_limit


def policy_video(policy, env: str, episodes: int, out: str | Path, seed: int = 0, fps: float | None = None,
                 max_steps: int | None = None, progress: bool = False) -> dict:
    """Write ``episodes`` greedy episodes of ``policy`` in ``env`` (episode k seeded ``seed + k``)
    into one video; returns what it wrote and every step (episode, t, action, logits, reward)."""
    from vkd_env.envs import action_names, render_fps

    if episodes < 1:
        raise VkdError(f"--episodes {episodes} is not a number of episodes", "pass --episodes 1 or more")
    if max_steps is not None and max_steps < 1:
        raise VkdError(f"--max-steps {max_steps} is not a number of steps", "pass --max-steps 1 or more")
    pixel_env, limit = _video_env(env)
    limits = [x for x in (limit, max_steps) if x is not None]
    limit = min(limits) if limits else float("inf")
    steps, returns, lengths = [], [], []
    bar = None
    try:
        if fps is None:
            fps = render_fps(pixel_env)
            if not (np.isfinite(fps) and 0 < fps <= 1000):  # the env's own metadata, not a user's --fps
                raise VkdError(f"{env}'s render_fps {fps:g} is not a frame rate in (0, 1000]", "pass e.g. --fps 30")
        names = action_names(pixel_env)
        with VideoFile(out, fps) as video:
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=episodes, desc=f"video {Path(out).name}", unit="ep")
            for episode in range(episodes):
                obs, _ = pixel_env.reset(seed=seed + episode)
                done, t, ret = False, 0, 0.0
                while not done:
                    full = pixel_env.render()
                    logits = policy.logits(obs[None])[0]
                    action = int(np.argmax(logits))
                    note = f"left: the env's {full.shape[1]}x{full.shape[0]} render"
                    k = full_scale(full.shape[0], obs.shape[1:])  # a small render is enlarged to fit the panel
                    if full.shape[1] * k > MAX_FULL_WIDTH:
                        raise VkdError(f"{env} renders {full.shape[1]}x{full.shape[0]} frames: enlarged x{k} to fit the "
                                       f"input panel they are {full.shape[1] * k} pixels wide (at most {MAX_FULL_WIDTH})",
                                       "vkd video draws renders at least ~100 pixels tall and not much wider than tall")
                    if k > 1:
                        full, note = upscale(full, k), f"{note} x{k}"
                    video.write(compose_frame(full, obs, t, action, logits, episode=episode, seed=seed + episode,
                                              ret=ret, action_names=names, note=note))
                    obs, reward, terminated, truncated, _ = pixel_env.step(action)
                    steps.append({"episode": episode, "t": t, "action": action,
                                  "logits": [float(z) for z in logits], "reward": float(reward)})
                    ret += reward
                    t += 1
                    done = terminated or truncated or t >= limit
                returns.append(ret)
                lengths.append(t)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(ret=f"{ret:.1f}")
    finally:
        pixel_env.close()
        if bar is not None:
            bar.close()
    return {"out": str(out), "env": env, "episodes": episodes, "seed": seed, "frames": video.frames,
            "size": list(video.size), "fps": fps, "codec": video.codec, "returns": returns, "lengths": lengths,
            "steps": steps}


def run(args: argparse.Namespace) -> int:
    """``vkd video``."""
    from vkd_env.envs import render_fps

    # --env (an unknown id, no rgb_array render: refused), --out and --fps first
    VideoFile(args.out, args.fps if args.fps is not None else render_fps(args.env)).abort()
    if args.max_steps is not None and args.max_steps < 1:
        raise VkdError(f"--max-steps {args.max_steps} is not a number of steps", "pass --max-steps 1 or more")
    policy = load_checked(args.policy, args.env, args.teacher)
    r = policy_video(policy, args.env, args.episodes, args.out, args.seed, args.fps, args.max_steps, progress=True)
    n = r["episodes"]
    seeds = f"seed {args.seed}" if n == 1 else f"seeds {args.seed}..{args.seed + n - 1}"
    print(f"wrote {r['out']}: {n} episode{'s' * (n != 1)} of {args.policy} on {args.env} ({seeds}), {r['frames']} frames "
          f"{r['size'][0]}x{r['size'][1]} at {r['fps']:g} fps ({r['codec']}); "
          f"return{'s' * (n != 1)} {' '.join(f'{x:.1f}' for x in r['returns'])}")
    return 0


# ----------------------------------------------------------------------------- vkd bag video
def read_frames(path: str | Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The ``/vkd/frame`` topic of a KD bag: (stamps [N], uint8 [N, 84, 84]) by stamp, or None for a
    bag without it (recorded before the topic existed). Chunks are read with the dataset reader's
    checks (declared sizes, the inflation ceilings, CRCs, every record inside its chunk)."""
    from vkd_train.bags import dataset as ds
    from vkd_train.bags import schema as bf

    path = Path(path)
    mcap = ds._mcap_file(path)
    stamps, frames = [], []
    with open(mcap, "rb") as f:
        file_size = os.fstat(f.fileno()).st_size
        summary = ds._summary(path, f, file_size)
        ids = {cid for cid, ch in summary.channels.items() if ch.topic == bf.FRAME}
        if not ids:
            return None
        budget, inflated = ds.MAX_INFLATE_RATIO * file_size + ds.MAX_CHUNK_BYTES, 0
        for ci in summary.chunk_indexes:
            if ci.message_index_offsets and not ids & set(ci.message_index_offsets):
                continue
            inflated += ci.uncompressed_size
            if inflated > budget:
                raise ds.DatasetError(f"{path}: {bf.FRAME}: its chunks declare more than {budget} decompressed bytes",
                                      "the file is damaged or not a vkd KD bag")
            data = ds._chunk_data(path, f, file_size, ci, bf.FRAME)
            where = f"chunk at file offset {ci.chunk_start_offset}"
            for pos, op, length in ds.scan_records(data, where, path, bf.FRAME):
                if op != ds.OP_MESSAGE:
                    continue
                cid, _seq, log_time, _pub = ds.MESSAGE.unpack_from(data, pos + ds.RECORD.size)
                if cid not in ids:
                    continue
                payload = data[pos + ds.MESSAGE_DATA: pos + ds.RECORD.size + length]
                try:
                    msg = bf.decode(payload, bf.FRAME)
                    ok = (msg.encoding, msg.height, msg.width, msg.step, len(msg.data)) == ("mono8", 84, 84, 84, 84 * 84)
                except Exception:  # noqa: BLE001 - rosbags fails in many ways on damaged CDR
                    ok = False
                if not ok:
                    raise ds.DatasetError(f"{path}: {bf.FRAME}: the message logged at {log_time} is not an 84x84 mono8 "
                                          f"Image ({where}, record at {pos})", "the file is damaged; re-record it")
                stamps.append(log_time)
                frames.append(np.asarray(msg.data, dtype=np.uint8).reshape(84, 84))
    order = np.argsort(np.array(stamps, dtype=np.int64), kind="stable")
    return (np.array(stamps, dtype=np.int64)[order],
            np.stack(frames)[order] if frames else np.zeros((0, 84, 84), np.uint8))


def _bag_env(env: str | None) -> tuple[tuple[str, ...] | None, float]:
    """(action names, render fps) of a bag's env; (None, DEFAULT_FPS) where it names none or its env cannot be
    made here (a bag from elsewhere: the video needs no env, only its frames)."""
    from vkd_env.envs import DEFAULT_FPS, action_names, render_fps

    if env is None:
        return None, DEFAULT_FPS
    try:
        return action_names(env), render_fps(env)
    except VkdError:
        return None, DEFAULT_FPS


def bag_video(bag: str | Path, episode: int, out: str | Path, fps: float | None = None, progress: bool = False) -> dict:
    """Write recorded episode ``episode`` (its number in the bag's transitions) of KD bag ``bag``: the
    84x84 frame upscaled on the left (``/vkd/frame``, or the observation's newest frame in bags without
    it), the recorded observation stack, teacher action and logits, reward and return."""
    from vkd_train.bags import schema as bf
    from vkd_train.bags.dataset import _episodes, read_bag, read_observations
    from vkd_train.bags.metadata import read_metadata

    bag = Path(bag)
    if not bag.exists():
        raise VkdError(f"bag {bag} does not exist", "pass a bag directory written by `vkd record --out`")
    env_id = (read_metadata(bag).get("custom_data") or {}).get("env_id", "")
    env = env_arg(env_id) if env_id else None
    names, env_fps = _bag_env(env)
    fps = env_fps if fps is None else fps
    video = VideoFile(out, fps)
    try:
        arrays = read_bag(bag)
        stamps, observations = read_observations(bag)
        if not np.array_equal(stamps, arrays.stamps):
            raise VkdError(f"{bag}: observations and teacher outputs are not aligned", "re-record the bag")
        episodes = {int(arrays.transitions[rows[0], 3]): rows for rows in _episodes(arrays)}
        if episode not in episodes:
            ids = sorted(episodes)
            have = f"{ids[0]}..{ids[-1]}" if ids == list(range(ids[0], ids[-1] + 1)) else ", ".join(map(str, ids))
            raise VkdError(f"{bag} has no episode {episode}: its {len(ids)} episodes are {have}",
                           f"pass --episode one of {have} (`vkd bag info {bag}` lists them)")
        rows = episodes[episode]
        frames = read_frames(bag)
        by_stamp = None
        if frames is not None and len(frames[0]):
            by_stamp = dict(zip(frames[0].tolist(), range(len(frames[0]))))
            missing = [int(s) for s in arrays.stamps[rows] if int(s) not in by_stamp]
            if missing:
                raise VkdError(f"{bag}: {bf.FRAME} has no frame for step stamp {missing[0]} of episode {episode} "
                               f"({len(missing)} missing)", "the bag is damaged; re-record it")
        source = (f"left: {bf.FRAME} (84x84 mono8) x{BAG_SCALE}" if by_stamp is not None else
                  f"left: the observation's newest frame x{BAG_SCALE} (no {bf.FRAME} in this bag)")
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(rows), desc=f"bag video {Path(out).name}", unit="step")
        ret = 0.0
        for row in rows:
            stamp = int(arrays.stamps[row])
            small = frames[1][by_stamp[stamp]] if by_stamp is not None else observations[row][-1]
            tr = arrays.transitions[row]
            video.write(compose_frame(upscale(small, BAG_SCALE), observations[row], int(tr[4]), int(arrays.actions[row]),
                                      arrays.logits[row], episode=episode, ret=ret, action_names=names,
                                      note=source + "; teacher's action"))
            ret += float(tr[0])
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        video.close()
    except BaseException:
        video.abort()
        raise
    return {"out": str(out), "bag": str(bag), "episode": episode, "frames": video.frames, "size": list(video.size),
            "fps": fps, "codec": video.codec, "return": ret, "frame_topic": by_stamp is not None,
            "actions": [int(a) for a in arrays.actions[rows]]}


def run_bag(args: argparse.Namespace) -> int:
    """``vkd bag video``."""
    r = bag_video(args.path, args.episode, args.out, args.fps, progress=True)
    left = ("/vkd/frame, the recorded 84x84 frame" if r["frame_topic"] else
            "the observation's newest 84x84 frame (this bag has no /vkd/frame topic)")
    print(f"wrote {r['out']}: episode {r['episode']} of {r['bag']}, {r['frames']} frames {r['size'][0]}x{r['size'][1]} "
          f"at {r['fps']:g} fps ({r['codec']}), return {r['return']:.1f}; left: {left}, upscaled x{BAG_SCALE}")
    return 0
