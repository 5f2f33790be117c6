"""Fuzzing checkpoint loading: a few hundred mutated checkpoints (byte flips and truncations of the
shipped CartPole teacher and of a small head, damaged pickles inside intact archives, structurally
wrong dicts) are loaded with ``checkpoint.load`` and ``load_policy`` in subprocesses, in batches.
Every outcome must be a success or a :class:`VkdError`; another exception, a hang or a crash by a
signal fails the test, attributed to the case that was loading."""
from __future__ import annotations

import io
import json
import os
import random
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEACHER = ROOT / "models" / "teachers" / "cartpole_seed0.pt"
CASES_PER_KIND = {"flip_teacher": 60, "truncate_teacher": 25, "flip_head": 80, "truncate_head": 30,
                  "pickle_teacher": 30, "pickle_head": 40}
STRUCT = ("not_a_dict", "no_format", "old_format", "format_only", "metadata_missing", "metadata_int",
          "metadata_bad_json", "metadata_list", "metadata_no_keys", "n_actions_str", "n_actions_huge",
          "n_actions_zero", "n_actions_bool", "head_unknown", "env_id_int", "sha_none", "teacher_int",
          "preprocess_bogus", "head_not_dict", "head_empty", "head_str_values", "head_wrong_shapes",
          "head_extra_key", "head_missing_key", "head_int_tensors", "head_bool_tensor", "head_nan",
          "encoder_wrong_shapes", "encoder_list", "encoder_sha_mismatch", "encoder_missing_key",
          "teacher_as_head", "head_as_teacher_kind", "other_env_head", "int_keys")


# ------------------------------------------------------------------------------ the worker side
def _struct_blob(name: str, head_blob: dict, teacher_blob: dict):
    import torch

    meta = json.loads(head_blob["metadata"])
    tmeta = json.loads(teacher_blob["metadata"])
    h = dict(head_blob)
    t = dict(teacher_blob)

    def with_meta(**kw):
        return {**h, "metadata": json.dumps({**meta, **kw})}

    first = next(iter(h["head"]))
    cases = {
        "not_a_dict": lambda: [1, 2, 3],
        "no_format": lambda: {k: v for k, v in h.items() if k != "format"},
        "old_format": lambda: {"state_dict": h["head"], "meta": meta},
        "format_only": lambda: {"format": h["format"]},
        "metadata_missing": lambda: {k: v for k, v in h.items() if k != "metadata"},
        "metadata_int": lambda: {**h, "metadata": 7},
        "metadata_bad_json": lambda: {**h, "metadata": "{not json"},
        "metadata_list": lambda: {**h, "metadata": "[1, 2]"},
        "metadata_no_keys": lambda: {**h, "metadata": "{}"},
        "n_actions_str": lambda: with_meta(n_actions="2"),
        "n_actions_huge": lambda: with_meta(n_actions=10**12),
        "n_actions_zero": lambda: with_meta(n_actions=0),
        "n_actions_bool": lambda: with_meta(n_actions=True),
        "head_unknown": lambda: with_meta(head="d7"),
        "env_id_int": lambda: with_meta(env_id=3),
        "sha_none": lambda: with_meta(encoder_sha256=None),
        "teacher_int": lambda: with_meta(teacher=5),
        "preprocess_bogus": lambda: {**t, "metadata": json.dumps({**tmeta, "preprocess": "bogus"})},
        "head_not_dict": lambda: {**h, "head": [torch.zeros(2)]},
        "head_empty": lambda: {**h, "head": {}},
        "head_str_values": lambda: {**h, "head": {k: "w" for k in h["head"]}},
        "head_wrong_shapes": lambda: {**h, "head": {k: torch.zeros(5, 3) for k in h["head"]}},
        "head_extra_key": lambda: {**h, "head": {**h["head"], "extra.weight": torch.zeros(2)}},
        "head_missing_key": lambda: {**h, "head": {k: v for k, v in h["head"].items() if k != first}},
        "head_int_tensors": lambda: {**h, "head": {k: v.to(torch.int64) for k, v in h["head"].items()}},
        "head_bool_tensor": lambda: {**h, "head": {k: v > 0 for k, v in h["head"].items()}},
        "head_nan": lambda: {**h, "head": {k: torch.full_like(v, float("nan")) for k, v in h["head"].items()}},
        "encoder_wrong_shapes": lambda: _rehash({**t, "encoder": {k: torch.zeros(3) for k in t["encoder"]}}),
        "encoder_list": lambda: {**t, "encoder": [1]},
        "encoder_sha_mismatch": lambda: {**t, "metadata": json.dumps({**tmeta, "encoder_sha256": "f" * 64})},
        "encoder_missing_key": lambda: _rehash({**t, "encoder": dict(list(t["encoder"].items())[1:])}),
        "teacher_as_head": lambda: {**h, "metadata": json.dumps({**meta, "head": "teacher"})},
        "head_as_teacher_kind": lambda: {**t, "metadata": json.dumps({**tmeta, "head": "d8"})},
        "other_env_head": lambda: with_meta(env_id="vkd/AcrobotPixels-v0", n_actions=3),
        "int_keys": lambda: {**h, "head": {1: v for v in h["head"].values()}},
    }
    return cases[name]()


def _rehash(blob):
    from vkd_policy.encoder import state_sha256

    meta = json.loads(blob["metadata"])
    meta["encoder_sha256"] = state_sha256(blob["encoder"])
    return {**blob, "metadata": json.dumps(meta)}


def _rezip_with_damaged_pickle(raw: bytes, rng: random.Random) -> bytes:
    """An intact archive (valid CRCs) whose data.pkl has flipped bytes: reaches torch's unpickler."""
    src = zipfile.ZipFile(io.BytesIO(raw))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = bytearray(src.read(info))
            if info.filename.endswith("data.pkl"):
                for _ in range(rng.randint(1, 4)):
                    data[rng.randrange(len(data))] = rng.randrange(256)
            dst.writestr(info.filename, bytes(data))
    return out.getvalue()


def _mutate(case: dict, bases: dict[str, bytes]) -> bytes:
    rng = random.Random(case["seed"])
    raw = bases[case["base"]]
    if case["kind"] == "truncate":
        return raw[: rng.randrange(len(raw))]
    if case["kind"] == "pickle":
        return _rezip_with_damaged_pickle(raw, rng)
    data = bytearray(raw)
    for _ in range(rng.randint(1, 8)):
        region = rng.random()
        if region < 0.35:  # local headers and the pickle at the front
            pos = rng.randrange(min(4096, len(data)))
        elif region < 0.7:  # the central directory at the end
            pos = len(data) - 1 - rng.randrange(min(2048, len(data)))
        else:
            pos = rng.randrange(len(data))
        data[pos] ^= 1 << rng.randrange(8)
    return bytes(data)


def worker(spec_file: str) -> int:
    """Load each case of the batch; one line per outcome. ``START id`` first, so a crash is attributed."""
    import torch

    from vkd_env.errors import VkdError
    from vkd_policy import checkpoint
    from vkd_policy.policy import load_policy

    spec = json.loads(Path(spec_file).read_text())
    bases = {name: Path(p).read_bytes() for name, p in spec["bases"].items()}
    blobs = {name: torch.load(p, weights_only=True) for name, p in spec["bases"].items()}
    target = Path(spec["scratch"])
    for case in spec["cases"]:
        print(f"START {case['id']}", flush=True)
        if case["kind"] == "struct":
            torch.save(_struct_blob(case["name"], blobs["head"], blobs["teacher"]), target)
        else:
            target.write_bytes(_mutate(case, bases))
        outcome = "ok"
        try:
            checkpoint.load(target)
            if case["base"] == "teacher":
                load_policy(target, expect_actions=2)  # composed with its own encoder
            else:
                load_policy(target, teacher=spec["bases"]["teacher"], expect_actions=2)
        except VkdError as error:
            outcome = "vkd " + str(error).splitlines()[0][:200].replace(str(target), "FILE")
        except BaseException as error:  # noqa: BLE001 - what the test is looking for
            outcome = f"FOREIGN {type(error).__name__}: {' '.join(str(error).split())[:300]}"
        print(f"DONE {case['id']} {outcome}", flush=True)
    return 0


# ------------------------------------------------------------------------------ the test side
def _cases() -> list[dict]:
    rng = random.Random(1234)
    cases = []
    for kind, n in CASES_PER_KIND.items():
        op, base = kind.split("_")
        for _ in range(n):
            cases.append({"kind": op, "base": base, "seed": rng.randrange(2**31)})
    on_teacher = ("preprocess_bogus", "encoder_wrong_shapes", "encoder_list", "encoder_sha_mismatch", "encoder_missing_key",
                  "head_as_teacher_kind")
    cases += [{"kind": "struct", "base": "teacher" if name in on_teacher else "head", "name": name, "seed": 0}
              for name in STRUCT]
    for k, case in enumerate(cases):
        case["id"] = k
    return cases


def _small_head(folder: Path) -> Path:
    import torch

    from vkd_policy import make_head
    from vkd_policy.checkpoint import load
    from vkd_policy.policy import save_head

    torch.manual_seed(0)
    teacher = load(TEACHER)
    return save_head(folder / "head_d8.pt", "d8", make_head("d8", 2), 2, teacher.metadata["env_id"],
                     teacher.metadata["encoder_sha256"], "models/teachers/cartpole_seed0.pt", {"fuzz": True})


def _run_batches(cases, bases, tmp_path, batches=4, timeout=120):
    """Run the cases in parallel batches (2 at a time); a batch that dies is resumed after the case it died on."""
    results, failures = {}, []
    todo = [cases[k::batches] for k in range(batches)]
    round_no = 0
    while todo:
        round_no += 1
        running = []
        for b, batch in enumerate(todo):
            spec = tmp_path / f"spec{round_no}_{b}.json"
            spec.write_text(json.dumps({"bases": {k: str(v) for k, v in bases.items()},
                                        "scratch": str(tmp_path / f"scratch{round_no}_{b}.pt"), "cases": batch}))
            log = open(tmp_path / f"log{round_no}_{b}.txt", "w+")
            env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONFAULTHANDLER="1")
            running.append((batch, log, subprocess.Popen([sys.executable, __file__, "--worker", str(spec)], stdout=log,
                                                         stderr=subprocess.STDOUT, env=env)))
        todo = []
        for batch, log, proc in running:
            try:
                code = proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
            log.seek(0)
            lines = log.read().splitlines()
            started = None
            for line in lines:
                if line.startswith("START "):
                    started = int(line.split()[1])
                elif line.startswith("DONE "):
                    _, cid, outcome = line.split(" ", 2)
                    results[int(cid)] = outcome
                    started = None
            if code != 0 and started is not None:
                why = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
                failures.append(f"case {cases[started]}: the loading process died ({why}):\n" + "\n".join(lines[-15:]))
                results[started] = "CRASH"
                rest = [c for c in batch if c["id"] not in results]
                if rest:
                    todo.append(rest)
            elif code != 0:
                failures.append(f"a batch failed before any case (exit code {code}):\n" + "\n".join(lines[-15:]))
    return results, failures


def test_every_mutated_checkpoint_loads_or_raises_vkd_error(tmp_path):
    assert TEACHER.is_file(), f"the shipped teacher {TEACHER} is missing"
    bases = {"teacher": TEACHER, "head": _small_head(tmp_path)}
    cases = _cases()
    assert len(cases) >= 300
    results, failures = _run_batches(cases, bases, tmp_path)
    foreign = [f"case {cases[cid]}: {outcome}" for cid, outcome in sorted(results.items()) if outcome.startswith("FOREIGN")]
    missing = [c for c in cases if c["id"] not in results]
    assert not failures and not foreign and not missing, "\n".join(failures + foreign + [f"no result: {missing[:5]}"])
    outcomes = [o.split(" ", 1)[0] for o in results.values()]
    assert outcomes.count("vkd") >= len(cases) // 2  # most mutations are refused by name ...
    struct = {c["name"]: results[c["id"]] for c in cases if c["kind"] == "struct"}
    assert struct["head_nan"] == "ok" and struct["head_int_tensors"] == "ok"  # ... well-formed ones still load
    loaded = {name: o for name, o in struct.items() if not o.startswith("vkd")}
    assert set(loaded) == {"head_nan", "head_int_tensors"}, loaded
    kinds = {}
    for cid, outcome in results.items():
        kinds.setdefault(f"{cases[cid]['kind']}_{cases[cid]['base']}", []).append(outcome.split(" ", 1)[0])
    print({k: {o: v.count(o) for o in set(v)} for k, v in kinds.items()})


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:
        sys.exit(worker(sys.argv[2]))
