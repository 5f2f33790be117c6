"""The ``vkd`` command: every step of the staged-KD workflow, one subcommand each.

Arguments are declared here (so ``vkd --help`` is instant); each subcommand's work
lives in its own module and is imported only when that subcommand runs. A user
mistake surfaces as :class:`vkd_env.errors.VkdError`, printed without a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable

from vkd_env.errors import VkdError

ANY_ENV = "cartpole, acrobot, or any gymnasium id with rgb_array rendering and discrete actions (e.g. LunarLander-v3)"


def _env(text: str) -> str:
    """An argparse type for ``--env``: a builtin name or a gymnasium id, checked by the command (vkd_env.envs.spec)."""
    if not text or text != text.strip() or any(c.isspace() for c in text):
        raise argparse.ArgumentTypeError(f"{text!r} is not an env name or gymnasium id")
    return text
HEADS = ("d512", "d16", "d8", "angle", "amplitude")
EXIT_USER_ERROR = 2


def _target(spec: str) -> Callable[[argparse.Namespace], int]:
    """Bind ``module:function`` lazily, so heavy imports happen only for the command run."""

    def call(args: argparse.Namespace) -> int:
        module, func = spec.split(":")
        return getattr(importlib.import_module(module), func)(args)

    return call


def _number(kind, low, what: str):
    """An argparse type: ``kind`` (int or float), finite, at least ``low``; argparse names the flag."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if value != value or value in (float("inf"), float("-inf")) or value < low:
            raise argparse.ArgumentTypeError(f"{text} must be {what}")
        return value

    return parse


POSITIVE_INT = _number(int, 1, "at least 1")
COUNT = _number(int, 0, "at least 0")
POSITIVE = _number(float, 1e-300, "a finite number above 0")


def _domain(text: str) -> int:
    value = _number(int, 0, "a ROS_DOMAIN_ID in 0..232")(text)
    if value > 232:
        raise argparse.ArgumentTypeError(f"{text} must be a ROS_DOMAIN_ID in 0..232")
    return value


def _namespace(p: argparse.ArgumentParser) -> None:
    p.add_argument("--namespace", default="/", metavar="NS",
                   help="ROS namespace of the nodes it starts (e.g. /robot1: topics /robot1/vkd/...; default /)")


def _readout(p: argparse.ArgumentParser) -> None:
    """The VQC heads' read-out, as head_node's parameters of the same names (vkd_policy.readout)."""
    p.add_argument("--shots", type=COUNT, default=0,
                   help="VQC heads: each <Z> from this many joint shots per frame, drawn from a generator seeded --seed "
                        "(default 0: exact)")
    p.add_argument("--noise", default="", metavar="SPEC",
                   help="VQC heads: noise model KEY=VALUE,... of depol, depol2, amp, phase, readout (default: none)")
    p.add_argument("--device-model", default="", metavar="NAME",
                   help="VQC heads: an IBM fake backend's calibration as an effective noise model, e.g. FakeTorino "
                        "(default: none)")


def _seed(p: argparse.ArgumentParser, default: int = 0) -> None:
    p.add_argument("--seed", type=COUNT, default=default, help=f"random seed (default {default})")


def _json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vkd",
        description="vkd: distil visual control policies into compact classical and quantum heads, "
        "and deploy them over ROS 2. Typical order: teacher -> record -> distill -> report -> "
        "deploy (`ros2 run vkd_policy head_node --ros-args -p head:=angle`).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("teacher", help="train a visual teacher (direct pixel RL, or the staged route)",
                       description="Train a pixel teacher and save it as a vkd_policy checkpoint (frozen encoder + "
                       "policy layer). Resumable: rerun the same command after an interruption.")
    p.add_argument("--env", type=_env, required=True, metavar="ENV", help=f"pixel environment: {ANY_ENV}")
    p.add_argument("--route", choices=("direct", "staged"), default="staged",
                   help="staged (default): state PPO -> DAgger bootstrap -> pixel PPO finetune; direct: pixel PPO only (hours)")
    p.add_argument("--out", required=True, help="checkpoint path to write (.pt); work files go to OUT.work/")
    _seed(p)
    p.add_argument("--state-steps", type=POSITIVE_INT, default=None,
                   help="staged: env steps of the state PPO teacher (default: the env's RL Zoo budget, e.g. 1e6 for "
                        "LunarLander-v3; 2e5 for an env the zoo lacks)")
    p.add_argument("--rounds", type=POSITIVE_INT, default=6, help="staged: at most this many DAgger rounds (default 6)")
    p.add_argument("--updates", type=POSITIVE_INT, default=1000, help="staged: Adam updates (batch 128) per DAgger round")
    p.add_argument("--finetune-steps", type=COUNT, default=20_000,
                   help="staged: pixel PPO steps, run only if the bootstrap misses its target (0 = never)")
    p.add_argument("--direct-steps", type=POSITIVE_INT, default=1_000_000, help="direct: pixel PPO env steps")
    p.add_argument("--eval-seed", type=COUNT, default=1_000_000, help="seed of the final evaluation's episode 0")
    p.add_argument("--eval-episodes", type=POSITIVE_INT, default=100,
                   help="episodes of the final evaluation, saved in the checkpoint (default 100, the paper's)")
    p.add_argument("--threads", type=POSITIVE_INT, default=2, help="torch CPU threads")
    p.add_argument("--preprocess", choices=("invert_diff", "invert", "scale"), default="invert_diff",
                   help="the encoder's input preprocessing (default invert_diff: inverted newest frame + scaled differences; "
                        "scale: SB3's plain obs / 255); it travels with the checkpoint")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.set_defaults(func=_target("vkd_train.learn.teacher:run"))

    p = sub.add_parser("evaluate", help="evaluate a policy checkpoint in the pixel env (vectorised, greedy)")
    p.add_argument("--policy", required=True, help="a teacher or head checkpoint (a head is composed with its teacher)")
    p.add_argument("--env", type=_env, required=True, metavar="ENV", help=f"pixel environment: {ANY_ENV}")
    p.add_argument("--episodes", type=POSITIVE_INT, default=100, help="episodes; episode k is seeded SEED + k (default 100)")
    p.add_argument("--threads", type=POSITIVE_INT, default=1,
                   help="torch CPU threads (default 1: batches of 16 frames gain little from more, and beside other "
                        "work torch's default of one per core stalls: 5.5x slower measured on 2 busy cores)")
    _readout(p)
    _seed(p)
    _json(p)
    p.set_defaults(func=_target("vkd_train.learn.evaluation:run"))

    p = sub.add_parser("video", help="render a policy's greedy episodes as a video (full-size frame, policy input, action, logits)",
                       description="Run greedy episodes as `vkd evaluate` does (episode k seeded SEED + k) and write them, "
                       "concatenated, into one video: per step the env's full-size render beside the policy's 84x84 input, "
                       "with step, action and logits drawn below.")
    p.add_argument("--policy", required=True, help="a teacher or head checkpoint (a head is composed with its teacher)")
    p.add_argument("--env", type=_env, required=True, metavar="ENV", help=f"pixel environment: {ANY_ENV}")
    p.add_argument("--episodes", type=POSITIVE_INT, default=1, help="episodes, one after another in one file (default 1)")
    p.add_argument("--out", required=True, help="video file to write: .mp4 (mp4v), or .avi (MJPG); an existing file is replaced")
    p.add_argument("--teacher", default=None, help="teacher checkpoint for a head (default: the one the head names)")
    p.add_argument("--fps", type=POSITIVE, default=None, help="frames per second (default: the env's render_fps)")
    p.add_argument("--max-steps", type=POSITIVE_INT, default=None,
                   help="at most this many steps per episode (default: all, up to the env's time limit)")
    _seed(p)
    p.set_defaults(func=_target("vkd_train.learn.video:run"))

    p = sub.add_parser("record", help="record teacher rollouts over ROS 2 into an MCAP bag")
    p.add_argument("--teacher", required=True, help="teacher checkpoint that acts and labels every step")
    p.add_argument("--env", type=_env, required=True, metavar="ENV", help=f"pixel environment: {ANY_ENV}")
    p.add_argument("--episodes", type=POSITIVE_INT, default=10, help="episodes to record (ignored with --steps)")
    p.add_argument("--steps", type=POSITIVE_INT, default=None,
                   help="record whole episodes until at least this many steps (instead of --episodes)")
    p.add_argument("--out", required=True, help="bag directory to create (never overwritten)")
    _seed(p)
    p.add_argument("--domain-id", type=_domain, default=None,
                   help="ROS_DOMAIN_ID for the recording's nodes (default: a private one derived from the pid)")
    _namespace(p)
    p.set_defaults(func=_target("vkd_train.launch.record:run"))

    p = sub.add_parser("launch", help="run one robot's loop (env_node + head_node) in a namespace until Ctrl-C",
                       description="Start env_node and head_node in --namespace on this shell's ROS_DOMAIN_ID, print "
                                   "each finished episode, stop both cleanly on Ctrl-C. Inspect it from another "
                                   "shell: `ros2 topic hz /robot1/vkd/action`, `ros2 lifecycle get /robot1/head_node`.")
    p.add_argument("--env", type=_env, default="cartpole", metavar="ENV", help=f"pixel environment (default cartpole): {ANY_ENV}")
    p.add_argument("--head", choices=["teacher", *HEADS], default="angle", help="policy to serve (default angle)")
    p.add_argument("--head-checkpoint", default=None, help="head checkpoint (default: the shipped one, models/heads/)")
    p.add_argument("--teacher", default=None, help="teacher checkpoint (default: the shipped one, models/teachers/)")
    p.add_argument("--episodes", type=COUNT, default=0, help="stop after N episodes (default 0: until Ctrl-C)")
    p.add_argument("--domain-id", type=_domain, default=None, help="ROS_DOMAIN_ID (default: this shell's, else 0)")
    _namespace(p)
    _seed(p)
    p.set_defaults(func=_target("vkd_train.launch.robot:run"))

    p = sub.add_parser("bag", help="inspect, replay or repair recorded bags")
    bag = p.add_subparsers(dest="bag_command", metavar="BAG_COMMAND", required=True)
    for name, text in (("info", "episodes, steps, returns and provenance of a bag"),
                       ("play", "replay recorded observations onto the observation topic"),
                       ("repair", "rebuild index and metadata of a bag whose recorder was killed")):
        q = bag.add_parser(name, help=text)
        q.add_argument("path", help="bag directory")
        if name == "info":
            _json(q)
        if name == "play":
            q.add_argument("--mode", choices=("lockstep", "rate"), default="lockstep",
                           help="lockstep: next observation once the previous is answered; rate: at --rate Hz")
            q.add_argument("--rate", type=float, default=50.0, help="observations per second in rate mode")
            _namespace(q)
        q.set_defaults(func=_target(f"vkd_train.bags.tools:{name}"))
    q = bag.add_parser("video", help="render one recorded episode as a video (frame, observation stack, teacher action, logits)")
    q.add_argument("path", help="bag directory")
    q.add_argument("--episode", type=COUNT, default=0, help="the recorded episode number (default 0; `vkd bag info` counts them)")
    q.add_argument("--out", required=True, help="video file to write: .mp4 (mp4v), or .avi (MJPG); an existing file is replaced")
    q.add_argument("--fps", type=POSITIVE, default=None, help="frames per second (default: the env's render_fps)")
    q.set_defaults(func=_target("vkd_train.learn.video:run_bag"))

    p = sub.add_parser("agreement", help="action agreement and KL of a student against a recorded teacher")
    p.add_argument("--bag", required=True, help="KD bag directory recorded by the teacher")
    p.add_argument("--policy", required=True, help="a head (composed with its teacher) or a teacher checkpoint")
    p.add_argument("--teacher", default=None, help="teacher checkpoint for a head (default: the one the head names)")
    _json(p)
    p.set_defaults(func=_target("vkd_train.learn.agreement:run"))

    p = sub.add_parser("features", help="what the Amplitude VQC sees of a teacher's frozen features (sparsity, norms, probes)",
                       description="Statistics of the recorded frozen features of KD bags: zero share, norm spread, share "
                       "of the norm in the top components, effective dimension, and how well the teacher's action is told "
                       "from the direction alone (what amplitude encoding keeps).")
    p.add_argument("--bag", nargs="+", required=True, help="KD bag directories")
    _seed(p)
    _json(p)
    p.set_defaults(func=_target("vkd_train.learn.features:run"))

    p = sub.add_parser("distill", help="distil a head offline from KD bags and evaluate it",
                       description="Train a head on a KD dataset with L = T^2 KL(softmax(zT/T) || softmax(zS/T)), "
                       "evaluating the composed student in the pixel env; writes best.pt, final.pt, result.json.")
    p.add_argument("--bag", nargs="+", required=True, help="KD bag directories (one teacher)")
    p.add_argument("--head", choices=HEADS, required=True, help="head to train")
    p.add_argument("--budget", type=int, default=None, help="at most this many steps, whole episodes (default: all)")
    p.add_argument("--temperature", type=float, default=2.0, help="distillation temperature T (default 2)")
    p.add_argument("--epochs", type=int, default=20, help="passes over the dataset (default 20)")
    p.add_argument("--batch-size", type=int, default=256, help="samples per Adam step (default 256)")
    p.add_argument("--lr", type=POSITIVE, default=None, help="Adam learning rate of classical heads and the angle bottleneck (default 1e-3)")
    p.add_argument("--lr-circuit", type=POSITIVE, default=None,
                   help="Adam learning rate of a VQC's rotation angles and read-out (default 1e-2)")
    _seed(p)
    p.add_argument("--eval-every", type=int, default=5, help="evaluate every K epochs (and at the end)")
    p.add_argument("--eval-episodes", type=int, default=100, help="episodes per evaluation (default 100)")
    p.add_argument("--eval-seed", type=COUNT, default=1_000_000, help="seed of evaluation episode 0")
    p.add_argument("--backend", choices=("fused", "default.qubit", "lightning.qubit"), default="fused",
                   help="VQC simulator (VQC heads only)")
    p.add_argument("--teacher", default=None, help="teacher checkpoint (default: the one the bags name)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from this head checkpoint's weights (a `vkd distill` result of the same head, teacher "
                        "and task; e.g. a noise-free head to fine-tune noise-aware) instead of a fresh initialisation")
    p.add_argument("--threads", type=POSITIVE_INT, default=1,
                   help="CPU threads (default 1: more threads on busy cores slow these small steps down); "
                        "torch's, and for a VQC head on the fused C kernels the kernels' during training")
    _readout(p)
    p.epilog = ("Noise-aware distillation: --shots/--noise/--device-model set the VQC head's read-out for training "
                "and for its evaluations. The forward pass reads <Z> out as set (N joint shots, the noisy state); the "
                "gradient is that of the exact noisy <Z> (straight-through under shots). See docs/hardware.md.")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--force", action="store_true", help="replace an existing result in --out")
    p.set_defaults(func=_target("vkd_train.learn.distill:run"))

    p = sub.add_parser("finetune", help="on-policy PPO from a distilled head (the warm start), resumable",
                       description="PPO in the pixel env of a student whose actor is the teacher's frozen encoder + a head "
                       "(a `vkd distill` checkpoint, or --random-head for a fresh one) and whose critic is a small MLP on the "
                       "frozen features. Prints the return before and after; writes OUT/final.pt (servable by head_node), "
                       "OUT/best.pt, OUT/result.json (the return curve). Rerun the same command to resume after an interruption.")
    p.add_argument("--student", default=None, help="the warm start: a head checkpoint written by `vkd distill`")
    p.add_argument("--random-head", choices=HEADS, default=None, help="instead: a freshly initialised head of this kind (needs --teacher)")
    p.add_argument("--teacher", default=None, help="teacher checkpoint (default: the one the student names)")
    p.add_argument("--env", type=_env, required=True, metavar="ENV", help=f"pixel environment (the checkpoint's): {ANY_ENV}")
    p.add_argument("--steps", type=POSITIVE_INT, default=50_000,
                   help="env steps of PPO, rounded up to whole chunks (default 50000)")
    p.add_argument("--out", required=True, help="output directory (work files in OUT/work/, for resuming)")
    _seed(p)
    p.add_argument("--unfreeze-last", action="store_true", help="also train the encoder's last linear layer (partially end-to-end)")
    p.add_argument("--n-envs", type=POSITIVE_INT, default=None, help="parallel env slots (default 8)")
    p.add_argument("--n-steps", type=POSITIVE_INT, default=None, help="steps per slot per PPO update (default 128)")
    p.add_argument("--epochs", type=POSITIVE_INT, default=None, help="PPO epochs per update (default 4)")
    p.add_argument("--minibatch", type=_number(int, 2, "at least 2 (advantages are normalised per minibatch)"), default=None,
                   help="samples per Adam step (default 256)")
    p.add_argument("--lr", type=POSITIVE, default=None, help="Adam learning rate of the actor's classical layers (default 3e-4)")
    p.add_argument("--lr-circuit", type=POSITIVE, default=None, help="... of a VQC's angles and read-out (default 3e-3)")
    p.add_argument("--lr-critic", type=POSITIVE, default=None, help="... of the critic (default 1e-3)")
    p.add_argument("--ent-coef", type=_number(float, 0, "at least 0"), default=None, help="entropy bonus (default 0)")
    p.add_argument("--critic-warmup", type=COUNT, default=None, help="first N updates train only the critic (default 2)")
    p.add_argument("--chunk", type=POSITIVE_INT, default=None, help="updates per chunk: fresh episodes, a saved state, "
                   "a curve point (default 5)")
    p.add_argument("--eval-episodes", type=POSITIVE_INT, default=None, help="episodes per curve point (default 20)")
    p.add_argument("--final-episodes", type=POSITIVE_INT, default=None, help="episodes of the final evaluation (default 100)")
    p.add_argument("--eval-seed", type=COUNT, default=None, help="seed of evaluation episode 0 (default 1000000)")
    p.add_argument("--threads", type=POSITIVE_INT, default=None, help="torch CPU threads (default 1)")
    p.add_argument("--force", action="store_true", help="write the result again over a finished one (resuming its work files)")
    p.set_defaults(func=_target("vkd_train.learn.finetune:run"))

    p = sub.add_parser("sweep", help="run a grid of distillations (resumable)",
                       description="Run every run of a grid (envs x teacher seeds x heads x budgets x replicas) "
                       "into one results folder. Rerun the same command to resume: finished runs are skipped, "
                       "a crashed run is retried once and then listed in failures.json.")
    p.add_argument("config", help="grid YAML, e.g. configs/paper_main.yaml")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine (default); ray: Ray tasks (pip install ray)")
    p.add_argument("--jobs", type=POSITIVE_INT, default=1, help="parallel runs (local: processes)")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: RAY_ADDRESS or a local Ray)")
    p.add_argument("--envs", nargs="+", type=_env, default=None, metavar="ENV", help="only these envs of the grid")
    p.add_argument("--teacher-seeds", nargs="+", type=int, default=None, help="only these teacher seeds of the grid")
    p.set_defaults(func=_target("vkd_train.learn.sweep:run"))

    p = sub.add_parser("warmstart", help="the warm-start experiment: a grid of `vkd finetune` runs (resumable)",
                       description="Fine-tune, for every env x teacher x head x start x replica of CONFIG, a student with PPO: "
                       "starts are the budget study's distilled students (a KD budget) or 'random' (a fresh head). Rerun the "
                       "same command to resume. Then `vkd report OUT --out DIR` draws the return curves.")
    p.add_argument("config", help="grid YAML, e.g. configs/finetune_warmstart.yaml")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local process pool (default) or Ray tasks")
    p.add_argument("--jobs", type=POSITIVE_INT, default=1, help="parallel runs")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: RAY_ADDRESS or a local Ray)")
    p.set_defaults(func=_target("vkd_train.learn.warmstart:run"))

    p = sub.add_parser("robustness", help="VQC heads read out with shots, noise and device models: a grid of evaluations (resumable)",
                       description="Evaluate, for every env x teacher x VQC head of CONFIG, the distilled student at each read-out: "
                       "the exact <Z>, N shots, depolarising noise, IBM device models (each cell what `vkd evaluate` prints "
                       "with those flags), and the classical reference head once. Rerun the same command to resume. Then "
                       "`vkd report OUT --out DIR` draws return against shots and against noise with 95 % CIs.")
    p.add_argument("config", help="grid YAML, e.g. configs/robustness.yaml")
    p.add_argument("--seed", type=COUNT, default=None,
                   help="evaluation seed: episode k is seeded SEED + k, the shots' generator and the transpiler SEED "
                        "(default: the config's `seed`, else 2000000)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local process pool (default) or Ray tasks")
    p.add_argument("--jobs", type=POSITIVE_INT, default=1, help="parallel cells")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: RAY_ADDRESS or a local Ray)")
    p.set_defaults(func=_target("vkd_train.learn.robustness:run"))

    p = sub.add_parser("report", help="tables (Markdown, CSV) and figures from a results folder")
    p.add_argument("results_dir", help="a sweep's results folder (runs/<name>), or any folder of result.json files")
    p.add_argument("--out", required=True, help="directory for report.md, tables (.md, .csv) and figures (.png)")
    p.add_argument("--seed", type=COUNT, default=0,
                   help="seed of the bootstrap resampling behind every 95 %% CI (default 0, as the committed reports)")
    p.set_defaults(func=_target("vkd_train.learn.robustness:run_report"))  # robustness cells, else report.run

    p = sub.add_parser("bench", help="side-by-side speed benchmarks, with ratios")
    bench = p.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    q = bench.add_parser("render", help="fast renderer vs gymnasium's reference render, both builtin envs; "
                                        "or, with --env ID, where a pixel step of any gymnasium id spends its time")
    q.add_argument("--frames", type=POSITIVE_INT, default=2000, help="frames per renderer and env (steps with --env)")
    q.add_argument("--env", type=_env, default=None, metavar="ID",
                   help="a gymnasium id (e.g. LunarLander-v3): step alone vs step + render() vs step + the "
                        "observation contract (default: the builtins' fast vs reference renderers)")
    _seed(q)
    _json(q)
    q.set_defaults(func=_target("vkd_train.bench.render:run"))
    q = bench.add_parser("heads", help="each head and backend: training step and inference latency")
    q.add_argument("--quick", action="store_true", help="tiny PennyLane batches (a smoke run, not a measurement)")
    _seed(q)
    _json(q)
    q.set_defaults(func=_target("vkd_train.bench.heads:run"))
    q = bench.add_parser("dataset", help="bag reading: fast CDR path vs rosbags AnyReader")
    q.add_argument("--steps", type=POSITIVE_INT, default=50_000, help="steps of the synthetic bag (default 50000)")
    q.add_argument("--bag", default=None, help="measure on this bag instead of a synthetic one")
    _seed(q)
    _json(q)
    q.set_defaults(func=_target("vkd_train.bench.dataset:run"))
    q = bench.add_parser("loop", help="lockstep steps/s and latency over ROS vs in-process")
    q.add_argument("--env", type=_env, default="cartpole", metavar="ENV",
                   help=f"pixel environment (default cartpole): {ANY_ENV}; needs its teacher in models/teachers/")
    q.add_argument("--steps", type=POSITIVE_INT, default=2000, help="steps measured per head over ROS")
    q.add_argument("--heads", nargs="+", default=["teacher", "d512", "d16", "d8", "angle", "amplitude"],
                   choices=["teacher", *HEADS], help="heads to measure (default: all)")
    q.add_argument("--input", nargs="+", default=["stacked"], choices=["stacked", "mono8", "rgb8", "png", "jpeg"],
                   help="how frames reach the head, each measured side by side: stacked (env_node's 4-frame stacks), "
                        "mono8 (84x84 grey frames), rgb8 (full-size renders), png (compressed mono8), jpeg (full-size "
                        "renders as JPEG, lossy: its return is reported, not claimed equal); default stacked")
    q.add_argument("--soak", type=POSITIVE_INT, default=0, metavar="N",
                   help="instead: N lockstep steps with the first --heads and --input; checks no step lost or repeated "
                        "and node memory growth < 20 MB (exit 1 if not)")
    _seed(q)
    _json(q)
    _namespace(q)
    q.set_defaults(func=_target("vkd_train.bench.loop:run"))
    q = bench.add_parser("finetune", help="vkd finetune's env steps/s: cached frozen features vs re-encoding every epoch")
    q.add_argument("--env", type=_env, default="cartpole", metavar="ENV",
                   help=f"pixel environment (default cartpole): {ANY_ENV}; needs its heads in models/heads/")
    q.add_argument("--heads", nargs="+", choices=HEADS, default=["d8", "angle", "amplitude"],
                   help="shipped heads to fine-tune (default d8 angle amplitude)")
    q.add_argument("--steps", type=POSITIVE_INT, default=8192, help="env steps per route and head (default 8192)")
    q.add_argument("--unfreeze-last", action="store_true", help="measure with the encoder's last layer trained too")
    _seed(q)
    _json(q)
    q.set_defaults(func=_target("vkd_train.bench.finetune:run"))
    q = bench.add_parser("readout", help="a VQC head's evaluation with finite shots against the exact one, side by side")
    q.add_argument("--env", type=_env, default="cartpole", metavar="ENV", help=f"pixel environment (default cartpole): {ANY_ENV}")
    q.add_argument("--heads", nargs="+", choices=("angle", "amplitude"), default=["angle", "amplitude"],
                   help="shipped VQC heads to evaluate (default angle amplitude)")
    q.add_argument("--episodes", type=POSITIVE_INT, default=100, help="episodes per evaluation (default 100)")
    q.add_argument("--shots", type=POSITIVE_INT, default=1024, help="shots per <Z> read-out (default 1024)")
    q.add_argument("--repeats", type=POSITIVE_INT, default=1, help="timed evaluations per side, best kept (default 1)")
    _seed(q)
    _json(q)
    q.set_defaults(func=_target("vkd_train.bench.readout:run"))
    q = bench.add_parser("noise", help="VQC heads with shots and noise: fused vs PennyLane default.mixed and default.qubit(shots)")
    q.add_argument("--samples", type=POSITIVE_INT, default=1,
                   help="samples per head on default.mixed (seconds each; default 1); default.qubit with shots runs 10x as many")
    q.add_argument("--noise", default="depol=1e-3,depol2=1e-2,amp=1e-3,phase=2e-3,readout=0.02/0.03",
                   help="noise model, KEY=VALUE,...: depol, depol2, amp, phase, readout (P or P01/P10)")
    q.add_argument("--device-model", default="FakeTorino", metavar="NAME",
                   help="device row: an IBM fake backend (qiskit_ibm_runtime.fake_provider), fast route vs qiskit-aer "
                        "(default FakeTorino; none: no device row)")
    q.add_argument("--device-shots", type=POSITIVE_INT, default=4096, help="device row: shots per sample (default 4096)")
    q.add_argument("--device-heads", nargs="+", choices=("angle", "amplitude"), default=["angle"],
                   help="device row: heads (default angle; amplitude's aer reference takes minutes)")
    _seed(q)
    _json(q)
    q.set_defaults(func=_target("vkd_train.bench.noise:run"))

    p = sub.add_parser("resources", help="what a QPU would cost: a VQC head transpiled to an IBM device model",
                       description="Transpile a VQC head's circuit (a generic sample) to an IBM fake backend's calibration "
                       "snapshot: depth, 2-qubit gates, SWAPs (the amplitude head's state preparation included), duration "
                       "from the calibration, and the wall time per action at N shots with the repetition delay, "
                       "against CartPole's 50 Hz and Acrobot's 5 Hz.")
    p.add_argument("--head", choices=("angle", "amplitude"), required=True, help="VQC head")
    p.add_argument("--device-model", default="FakeTorino", metavar="NAME",
                   help="IBM fake backend from qiskit_ibm_runtime.fake_provider, e.g. FakeTorino (default), FakeFez")
    p.add_argument("--shots", type=POSITIVE_INT, default=1024, help="shots per action (default 1024)")
    p.add_argument("--optimization-level", type=int, choices=(0, 1, 2, 3), default=1,
                   help="Qiskit transpiler optimization level (default 1: in qiskit 2.3.0 levels 2 and 3 re-synthesise "
                        "these circuits inexactly, docs/hardware.md)")
    p.add_argument("--seed", type=COUNT, default=0, help="seed of the sample and of the transpiler (seed_transpiler; default 0)")
    _json(p)
    p.set_defaults(func=_target("vkd_train.bench.resources:run"))

    p = sub.add_parser("demo", help="the whole pipeline at small scale (what `make demo` runs)")
    _seed(p)
    p.add_argument("--env", type=_env, default="cartpole", metavar="ENV", help=f"pixel environment (default cartpole): {ANY_ENV}")
    p.add_argument("--teacher", default=None, help="teacher checkpoint (default: the shipped seed-0 teacher, models/teachers/)")
    p.add_argument("--episodes", type=POSITIVE_INT, default=6, help="teacher episodes to record")
    p.add_argument("--epochs", type=POSITIVE_INT, default=10, help="distillation epochs per head")
    p.add_argument("--deploy-episodes", type=POSITIVE_INT, default=5, help="episodes per deployed policy over ROS 2")
    p.add_argument("--out", default=None, help="output folder (default runs/demo/<timestamp>)")
    p.set_defaults(func=_target("vkd_train.cli.demo:run"))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USER_ERROR
    try:
        return int(args.func(args) or 0)
    except VkdError as error:
        print(f"vkd {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"vkd {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `vkd bag info BAG | head`
        return 0


if __name__ == "__main__":
    sys.exit(main())
