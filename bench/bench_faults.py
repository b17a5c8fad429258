"""Kill/resume fault campaign through the real CLI: SIGKILL, re-run, compare with an uninterrupted run.

    python bench/bench_faults.py                                   # 5 kills per stage, /tmp/bench_faults
    OMP_NUM_THREADS=1 nice -n 10 python bench/bench_faults.py --kills 3 --out /tmp/bench_faults
    python bench/bench_faults.py --kills 2 --only extract train    # some scenarios only

Every command is `python -m pvi_pipeline ...` in its own process (own session, so a SIGKILL takes
the whole command), with one torch thread (`--threads 1`, `OMP_NUM_THREADS=1`). Per stage: one
uninterrupted reference, then `--kills` runs that are SIGKILLed once a seeded random number of
progress markers has appeared (committed units in `<store>/_ledger/done/`, rows of
`<run>/metrics.jsonl`, parts in `<eval>/rollouts_parts/`, commit records in
`<dataset>/meta/pvi_commits/`) plus a random delay, so the kill lands anywhere, also inside a
unit, a checkpoint write or the start-up. Each killed output is then finished by re-running the
same command (`--resume` for train) and compared with the reference:

- extract: sha256 of every array file of the store (`array_digests`) and the manifest table;
- train: the final checkpoint's safetensors weights (torch.equal) and metrics.jsonl steps + losses;
- eval: rollouts.parquet rows without the time_s column;
- demos: the data parquet tables, meta/episodes + meta/tasks parquet, info.json, stats.json,
  pvi_seeds.json and the set of files (the mp4 bytes are recorded too, not judged).

Extra scenarios: three `extract` on one --out at once, one SIGKILLed while it holds a unit; two
`train` / two `eval` started at once on one --out (exactly one must be refused with exit code 2
and "another ... is writing here", the other must finish identical to the reference); SIGTERM of
`train` (exit code 75, then `--resume` identical to the reference).

Corruption scenarios (e)-(g): a copy of the reference cache, run or dataset gets one byte
flipped (XOR 0xFF at a seeded offset), one file deleted, or one file cut to half its length; the
next stage must then exit 2 with an error that names the damaged unit or file, and never report
success (for a dataset, a changed file may instead change the dataset's identity, which makes
`extract` refuse the cache that was built from the old content).

Scenario (h): `demos` SIGKILLs itself at the k-th metadata write of the writer's finalize (for
every k, and once after the last), then the same command is re-run: the dataset must equal the
uninterrupted reference, as for the random kills.

Prints a markdown table (scenario | runs | identical | refused (as expected) | failed) and the total
wall time, writes OUT/faults.json with every run's details (kill point, return codes, identity) and
keeps every log under OUT/logs/. Exits 1 if any run is not identical or not refused as expected.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the test fixtures' dataset writers and array_digests

os.environ.setdefault("MUJOCO_GL", "egl")

# Sizes: tiny, so that the campaign is minutes on 2 cores.
DATASET_EPISODES, DATASET_LENGTH, DATASET_IMAGE = 5, 24, (24, 32)
TRAIN_STEPS = 30
EVAL_TASK, EVAL_EPISODES, EVAL_MAX_STEPS = "press_button", 6, 30
DEMOS_TASK, DEMOS_EPISODES, DEMOS_IMAGE = "press_button", 3, "48x64"
CMD_TIMEOUT_S = 600.0
SCENARIOS = [
    "extract",
    "train",
    "eval",
    "demos",
    "extract-concurrent",
    "train-pair",
    "eval-pair",
    "train-sigterm",
    "corrupt-cache",
    "corrupt-weights",
    "corrupt-dataset",
    "demos-finalize",
]
TITLES = {
    "extract": "extract: SIGKILL, re-run",
    "train": "train: SIGKILL, --resume",
    "eval": "eval: SIGKILL, re-run",
    "demos": "demos: SIGKILL, re-run",
    "extract-concurrent": "(a) 3 extract on one --out, one SIGKILLed",
    "train-pair": "(b) 2 train on one --out at once",
    "eval-pair": "(c) 2 eval on one --out at once",
    "train-sigterm": "(d) train: SIGTERM (exit 75), --resume",
    "corrupt-cache": "(e) cache chunk flipped / deleted / truncated: train refuses",
    "corrupt-weights": "(f) model.safetensors flipped / deleted / truncated: eval and --init refuse",
    "corrupt-dataset": "(g) data parquet flipped / deleted / truncated: extract refuses",
    "demos-finalize": "(h) demos: SIGKILL at each write of finalize, re-run",
}
# The writes LeRobotWriter.finalize makes (tasks, episodes, stats, seeds, info, checksum manifest):
# scenario (h) kills the command at each of them, and once after the last.
FINALIZE_WRITES = 6
CORRUPTIONS = ("flip", "delete", "truncate")
CORRUPT_CACHE_STEPS = 150  # about 4 epochs of the 5-episode reference cache at batch 4


# --- running commands ------------------------------------------------------------------------


class Bench:
    def __init__(self, out: Path, seed: int):
        self.out = out
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.rng = random.Random(seed)
        self.env = os.environ | {
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "TQDM_DISABLE": "1",
        }

    def start(
        self, name: str, argv: list[str], prelude: str | None = None, env: dict | None = None
    ) -> subprocess.Popen:
        """Start `python -m pvi_pipeline argv` in its own session; stdout+stderr to logs/name.log.

        prelude: Python run in the command's process before the CLI (a fault to inject)."""
        log = open(self.logs / f"{name}.log", "w")
        log.write("$ pvi-pipeline " + " ".join(argv) + "\n")
        log.flush()
        if prelude is None:
            cmd = [sys.executable, "-m", "pvi_pipeline", *argv]
        else:
            cmd = [sys.executable, "-c", prelude + "\nfrom pvi_pipeline.cli import main\nmain()", *argv]
        proc = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=self.env | (env or {}),
            cwd=self.out,
            start_new_session=True,
        )
        proc.log_path = self.logs / f"{name}.log"  # type: ignore[attr-defined]
        proc.t0 = time.perf_counter()  # type: ignore[attr-defined]
        log.close()
        return proc

    def wait(self, proc: subprocess.Popen, timeout: float = CMD_TIMEOUT_S) -> int:
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return -999  # our own mark: timed out

    def run(self, name: str, argv: list[str], prelude: str | None = None, env: dict | None = None) -> dict:
        proc = self.start(name, argv, prelude, env)
        rc = self.wait(proc)
        return {"rc": rc, "wall_s": round(time.perf_counter() - proc.t0, 2), "log": str(proc.log_path)}


def log_tail(path: str | Path, n: int = 600) -> str:
    try:
        return Path(path).read_text(errors="replace")[-n:]
    except OSError:
        return ""


def kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


def kill_at(
    bench: Bench, proc: subprocess.Popen, markers, k: int, delay: float, sig=signal.SIGKILL, ready=None
):
    """Wait until `markers()` >= k (and `ready()` when k == 0), sleep `delay`, send `sig`.

    Returns the kill point: markers seen when the signal went, seconds since start, and whether
    the command was still running (else it finished before its kill point)."""
    deadline = time.perf_counter() + CMD_TIMEOUT_S
    while proc.poll() is None and time.perf_counter() < deadline:
        if markers() >= k and (k > 0 or ready is None or ready()):
            break
        time.sleep(0.01)
    if delay > 0 and proc.poll() is None:
        time.sleep(delay)
    alive = proc.poll() is None
    seen = markers()
    at_s = time.perf_counter() - proc.t0
    if alive:
        if sig == signal.SIGKILL:
            kill_group(proc, sig)
        else:
            os.kill(proc.pid, sig)  # the main process only, as a scheduler's pre-emption does
    rc = bench.wait(proc)
    return {
        "wait_markers": k,
        "extra_delay_s": round(delay, 3),
        "markers_at_kill": seen,
        "killed_at_s": round(at_s, 2),
        "signalled": alive,
        "rc_killed": rc,
    }


def count(folder: Path, pattern: str) -> int:
    try:
        return sum(1 for _ in folder.glob(pattern))
    except OSError:
        return 0


def metric_rows(run: Path) -> int:
    try:
        return (run / "metrics.jsonl").read_bytes().count(b"\n")
    except OSError:
        return 0


def litter(root: Path) -> list[str]:
    """Temp files or folders left behind (what a crash may leave and a finished run must not)."""
    if not root.exists():
        return []
    return sorted(
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.name.startswith(".tmp") or p.name.endswith((".tmp", ".partial", ".tmp.mp4"))
    )


# --- what "identical" means per stage ---------------------------------------------------------


def array_digests(store: Path) -> dict[str, str]:
    from _extract_fixtures import array_digests as digests

    return digests(store)


def extract_state(store: Path) -> dict:
    from pvi_pipeline.cache import CacheStore

    return {"digests": array_digests(store), "manifest": CacheStore.open(store).manifest()}


def compare_extract(store: Path, ref: dict) -> tuple[bool, str]:
    try:
        got = extract_state(store)
    except Exception as err:  # a store that does not open is a difference, not a crash of the bench
        return False, f"cannot read the store: {err!r}"
    a, b = ref["digests"], got["digests"]
    if a != b:
        missing, extra = sorted(set(a) - set(b)), sorted(set(b) - set(a))
        changed = sorted(k for k in set(a) & set(b) if a[k] != b[k])
        return False, f"array files differ: missing {missing[:5]}, extra {extra[:5]}, changed {changed[:5]}"
    if not ref["manifest"].equals(got["manifest"]):
        return False, "manifest differs"
    return True, f"{len(a)} array files equal"


def train_state(run: Path) -> dict:
    from pvi_pipeline.training.checkpoint import last_checkpoint
    from pvi_pipeline.training.metrics import read_metrics

    ck = last_checkpoint(run / "checkpoints")
    rows = read_metrics(run)
    return {
        "step": ck.step if ck else None,
        "weights": ck.load_weights() if ck else {},
        "metrics": [(r["step"], r["loss"]) for r in rows],
    }


def compare_train(run: Path, ref: dict) -> tuple[bool, str]:
    import torch

    try:
        got = train_state(run)
    except Exception as err:
        return False, f"cannot read the run: {err!r}"
    if got["step"] != ref["step"]:
        return False, f"last checkpoint at step {got['step']}, reference {ref['step']}"
    a, b = ref["weights"], got["weights"]
    if a.keys() != b.keys():
        return False, f"weight keys differ: {sorted(set(a) ^ set(b))[:5]}"
    diff = [k for k in a if not torch.equal(a[k], b[k])]
    if diff:
        return False, f"{len(diff)} of {len(a)} tensors differ, e.g. {diff[:3]}"
    if got["metrics"] != ref["metrics"]:
        steps = [s for s, _ in got["metrics"]]
        bad = [s for (s, x), (_, y) in zip(got["metrics"], ref["metrics"], strict=False) if x != y]
        return (
            False,
            f"metrics.jsonl differs: steps {steps[:3]}..{steps[-3:]} ({len(steps)} rows), losses at {bad[:5]}",
        )
    return True, f"{len(a)} tensors and {len(ref['metrics'])} losses equal"


def eval_state(folder: Path) -> dict:
    import pyarrow.parquet as pq

    rows = pq.read_table(folder / "rollouts.parquet").to_pylist()
    return {
        "rows": [{k: v for k, v in r.items() if k != "time_s"} for r in rows],
        "videos": file_digests(folder, "videos"),
    }


def compare_eval(folder: Path, ref: dict) -> tuple[bool, str]:
    try:
        got = eval_state(folder)
    except Exception as err:
        return False, f"cannot read rollouts.parquet: {err!r}"
    if got["rows"] != ref["rows"]:
        keys = [(r["task"], r["episode_ix"]) for r in got["rows"]]
        return (
            False,
            f"rollouts differ: {len(got['rows'])} rows {keys} vs {len(ref['rows'])} in the reference",
        )
    note = "" if got["videos"] == ref["videos"] else " (videos differ byte-wise)"
    return True, f"{len(ref['rows'])} rollouts equal{note}"


def file_digests(root: Path, sub: str) -> dict[str, str]:
    base = root / sub
    if not base.exists():
        return {}
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(base.rglob("*"))
        if p.is_file()
    }


def demos_state(root: Path) -> dict:
    import pyarrow.parquet as pq

    tables = {
        str(p.relative_to(root)): pq.read_table(p)
        for sub in ("data", "meta/episodes")
        for p in sorted((root / sub).rglob("*.parquet"))
    }
    tables["meta/tasks.parquet"] = pq.read_table(root / "meta/tasks.parquet")
    jsons = {
        n: json.loads((root / n).read_text())
        for n in ("meta/info.json", "meta/stats.json", "meta/pvi_seeds.json")
    }
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    return {"tables": tables, "jsons": jsons, "files": files, "videos": file_digests(root, "videos")}


def compare_demos(root: Path, ref: dict) -> tuple[bool, str]:
    try:
        got = demos_state(root)
    except Exception as err:
        return False, f"cannot read the dataset: {err!r}"
    if got["files"] != ref["files"]:
        a, b = set(ref["files"]), set(got["files"])
        return False, f"files differ: missing {sorted(a - b)[:5]}, extra {sorted(b - a)[:5]}"
    bad = [k for k in ref["tables"] if not ref["tables"][k].equals(got["tables"].get(k))]
    if bad:
        return False, f"parquet tables differ: {bad}"
    bad = [k for k in ref["jsons"] if ref["jsons"][k] != got["jsons"][k]]
    if bad:
        return False, f"metadata differs: {bad}"
    rows = sum(t.num_rows for k, t in ref["tables"].items() if k.startswith("data/"))
    differ = sorted(k for k in ref["videos"] if ref["videos"][k] != got["videos"].get(k))
    note = f" (mp4 bytes differ: {differ})" if differ else ""
    return True, f"{rows} frame rows, episode metadata equal{note}"


# --- the scenarios ----------------------------------------------------------------------------


class Campaign:
    def __init__(self, args):
        self.args = args
        self.out: Path = args.out
        self.bench = Bench(self.out, args.seed)
        self.rng = self.bench.rng
        self.runs: list[dict] = []
        self.refs: dict[str, dict] = {}
        self.dataset = self.out / "data" / "dataset"

    # commands
    def extract_argv(self, store: Path) -> list[str]:
        return ["extract", "--dataset", str(self.dataset), "--out", str(store), "--frames", "2",
                "--batch-size", "8", "--threads", "1"]  # fmt: skip

    def train_argv(self, run: Path) -> list[str]:
        return ["train", "--cache", str(self.ref_cache), "--method", "base", "--out", str(run),
                "--steps", str(TRAIN_STEPS), "--batch-size", "4", "--lr", "2e-3", "--checkpoint-every", "5",
                "--log-every", "1", "--seed", "3", "--threads", "1", "--device", "cpu"]  # fmt: skip

    def eval_argv(self, folder: Path) -> list[str]:
        return ["eval", "--run", str(self.ref_run), "--task", EVAL_TASK, "--episodes", str(EVAL_EPISODES),
                "--max-steps", str(EVAL_MAX_STEPS), "--videos", "1", "--seed", "0", "--device", "cpu",
                "--out", str(folder)]  # fmt: skip

    def demos_argv(self, root: Path) -> list[str]:
        return ["demos", "--task", DEMOS_TASK, "--episodes", str(DEMOS_EPISODES), "--image-size", DEMOS_IMAGE,
                "--seed", "0", "--out", str(root)]  # fmt: skip

    @property
    def ref_cache(self) -> Path:
        return self.out / "extract" / "ref.zarr"

    @property
    def ref_run(self) -> Path:
        return self.out / "train" / "ref"

    def record(self, scenario: str, **row) -> dict:
        row = {"scenario": scenario, **row}
        self.runs.append(row)
        ok = "ok" if row.get("ok") else "FAILED"
        kill = row.get("kill") or {}
        if "at_write" in kill:
            where = f" killed at metadata write {kill['at_write']}"
        elif kill:
            where = f" killed at {kill.get('killed_at_s')} s after {kill.get('markers_at_kill')} markers"
        else:
            where = ""
        print(f"  [{ok}] {scenario} #{row.get('index')}{where}: {row.get('detail')}", flush=True)
        return row

    def reference(self, stage: str) -> dict:
        """The uninterrupted run of `stage` (made once; the others depend on extract and train)."""
        if stage in self.refs:
            return self.refs[stage]
        if stage in ("extract", "train") and not self.dataset.exists():
            from train_helpers import write_learnable_dataset

            self.dataset.parent.mkdir(parents=True, exist_ok=True)
            write_learnable_dataset(
                self.dataset, episodes=DATASET_EPISODES, length=DATASET_LENGTH, image_size=DATASET_IMAGE
            )
        if stage in ("train", "eval"):
            self.reference("extract")
        if stage == "eval":
            self.reference("train")
        path, argv, read = {
            "extract": (self.ref_cache, self.extract_argv, extract_state),
            "train": (self.ref_run, self.train_argv, train_state),
            "eval": (self.out / "eval" / "ref", self.eval_argv, eval_state),
            "demos": (self.out / "demos" / "ref", self.demos_argv, demos_state),
        }[stage]
        path.parent.mkdir(parents=True, exist_ok=True)
        res = self.bench.run(f"{stage}-ref", argv(path))
        if res["rc"] != 0:
            raise SystemExit(f"the {stage} reference failed (rc {res['rc']}): {log_tail(res['log'], 2000)}")
        print(f"  {stage} reference: {res['wall_s']} s", flush=True)
        self.refs[stage] = read(path) | {"wall_s": res["wall_s"]}
        return self.refs[stage]

    def kill_plan(self, stage: str, path: Path):
        """(markers, k, delay, ready) for one SIGKILL of `stage` writing `path`."""
        r = self.rng
        if stage == "extract":
            k = r.randint(0, DATASET_EPISODES - 1)
            return (
                (lambda: count(path / "_ledger" / "done", "*.json")),
                k,
                r.uniform(0, 2.0 if k == 0 else 0.3),
                path.exists,
            )
        if stage == "train":
            return (lambda: metric_rows(path)), r.randint(1, TRAIN_STEPS - 2), r.uniform(0, 0.2), None
        if stage == "eval":
            k = r.randint(0, EVAL_EPISODES - 1)
            ready = (path / "eval_config.json").exists
            return (
                (lambda: count(path / "rollouts_parts", "*.parquet")),
                k,
                r.uniform(0, 6.0 if k == 0 else 0.4),
                ready,
            )
        k = r.randint(0, DEMOS_EPISODES - 1)
        return (
            (lambda: count(path / "meta" / "pvi_commits", "episode_*.json")),
            k,
            r.uniform(0, 6.0),
            path.exists,
        )

    def kills(self, stage: str) -> None:
        ref = self.reference(stage)
        argv_of = {"extract": self.extract_argv, "train": self.train_argv, "eval": self.eval_argv,
                   "demos": self.demos_argv}[stage]  # fmt: skip
        compare = {"extract": compare_extract, "train": compare_train, "eval": compare_eval,
                   "demos": compare_demos}[stage]  # fmt: skip
        for i in range(self.args.kills):
            path = self.out / stage / f"kill-{i}"
            markers, k, delay, ready = self.kill_plan(stage, path)
            start = time.perf_counter()
            proc = self.bench.start(f"{stage}-kill-{i}", argv_of(path))
            kill = kill_at(self.bench, proc, markers, k, delay, ready=ready)
            left = litter(path)
            rerun_argv = argv_of(path) + (["--resume"] if stage == "train" else [])
            rerun = self.bench.run(f"{stage}-kill-{i}-rerun", rerun_argv)
            same, detail = (
                compare(path, ref)
                if rerun["rc"] == 0
                else (False, f"re-run rc {rerun['rc']}: {log_tail(rerun['log'])}")
            )
            self.record(stage, index=i, kill=kill, litter_after_kill=left, rerun=rerun, identical=same,
                        litter=litter(path), ok=same, detail=detail, wall_s=round(time.perf_counter() - start, 2))  # fmt: skip

    def extract_concurrent(self) -> None:
        ref = self.reference("extract")
        for i in range(self.args.repeats):
            path = self.out / "extract-concurrent" / f"run-{i}"
            start = time.perf_counter()
            victim = self.rng.randrange(3)
            k = self.rng.randint(0, DATASET_EPISODES - 2)
            procs = [
                self.bench.start(f"extract-concurrent-{i}-p{j}", self.extract_argv(path)) for j in range(3)
            ]
            victim_pids = {procs[victim].pid}
            # SIGKILL the victim while it holds a unit's lease, once k units are committed.
            deadline = time.perf_counter() + CMD_TIMEOUT_S
            holds = False
            while procs[victim].poll() is None and time.perf_counter() < deadline:
                if count(path / "_ledger" / "done", "*.json") >= k:
                    holds = any(info.get("pid") in victim_pids for info in leases(path))
                    if holds:
                        break
                time.sleep(0.01)
            delay = self.rng.uniform(0, 0.2)
            time.sleep(delay)
            alive = procs[victim].poll() is None
            seen = count(path / "_ledger" / "done", "*.json")
            at_s = time.perf_counter() - procs[victim].t0
            if alive:
                kill_group(procs[victim])
            kill = {"victim": victim, "wait_markers": k, "extra_delay_s": round(delay, 3), "held_a_lease": holds,
                    "markers_at_kill": seen, "killed_at_s": round(at_s, 2), "signalled": alive,
                    "rc_killed": self.bench.wait(procs[victim])}  # fmt: skip
            survivors = [self.bench.wait(p) for j, p in enumerate(procs) if j != victim]
            committed = count(path / "_ledger" / "done", "*.json")
            rerun = self.bench.run(f"extract-concurrent-{i}-rerun", self.extract_argv(path))
            same, detail = (
                compare_extract(path, ref) if rerun["rc"] == 0 else (False, f"re-run rc {rerun['rc']}")
            )
            ok = same and all(rc == 0 for rc in survivors)
            if not all(rc == 0 for rc in survivors):
                tails = [log_tail(p.log_path) for j, p in enumerate(procs) if j != victim]
                detail += f"; survivors rc {survivors}: {tails}"
            detail += f"; {committed}/{DATASET_EPISODES} units committed by the survivors"
            self.record("extract-concurrent", index=i, kill=kill, survivors_rc=survivors,
                        committed_by_survivors=committed, rerun=rerun, identical=same, litter=litter(path),
                        ok=ok, detail=detail, wall_s=round(time.perf_counter() - start, 2))  # fmt: skip

    def pair(self, stage: str) -> None:
        """Two identical commands on one --out, started at once: one writes, one is refused."""
        ref = self.reference(stage)
        argv_of, compare, what = {
            "train": (self.train_argv, compare_train, "another train run is writing here"),
            "eval": (self.eval_argv, compare_eval, "another eval is writing here"),
        }[stage]
        for i in range(self.args.repeats):
            path = self.out / f"{stage}-pair" / f"run-{i}"
            start = time.perf_counter()
            procs = [self.bench.start(f"{stage}-pair-{i}-p{j}", argv_of(path)) for j in range(2)]
            rcs = [self.bench.wait(p) for p in procs]
            logs = [log_tail(p.log_path, 4000) for p in procs]
            refused = [j for j in range(2) if rcs[j] == 2 and what in logs[j].replace("\n", " ")]
            winners = [j for j in range(2) if rcs[j] == 0]
            as_expected = len(refused) == 1 and len(winners) == 1
            same, detail = compare(path, ref) if winners else (False, "no run finished")
            if not as_expected:
                detail = f"return codes {rcs} (expected one 0 and one 2 with {what!r}); " + detail
            else:
                detail = f"p{refused[0]} refused (rc 2), p{winners[0]} finished: " + detail
            self.record(f"{stage}-pair", index=i, rcs=rcs, refused=as_expected, identical=same,
                        refusal=logs[refused[0]][-400:] if refused else None, ok=as_expected and same,
                        detail=detail, wall_s=round(time.perf_counter() - start, 2))  # fmt: skip

    def train_sigterm(self) -> None:
        ref = self.reference("train")
        for i in range(self.args.kills):
            path = self.out / "train-sigterm" / f"run-{i}"
            start = time.perf_counter()
            # a step takes ~0.1 s: leave room for the signal to land before the last one
            k, delay = self.rng.randint(1, TRAIN_STEPS - 5), self.rng.uniform(0, 0.2)
            proc = self.bench.start(f"train-sigterm-{i}", self.train_argv(path))
            kill = kill_at(self.bench, proc, lambda p=path: metric_rows(p), k, delay, sig=signal.SIGTERM)
            from pvi_pipeline.training.checkpoint import last_checkpoint

            ck = last_checkpoint(path / "checkpoints")
            kill["checkpoint_after_term"] = ck.step if ck else None
            text = log_tail(proc.log_path, 4000)
            exit_ok = kill["rc_killed"] == 75 and "pre-empted" in text
            # the signal landed after the last step: a finished run (rc 0, final checkpoint) is right
            finished = kill["rc_killed"] == 0 and kill["checkpoint_after_term"] == TRAIN_STEPS
            kill["signalled"] = kill.get("signalled", True) and not finished
            rerun = self.bench.run(f"train-sigterm-{i}-resume", self.train_argv(path) + ["--resume"])
            same, detail = (
                compare_train(path, ref) if rerun["rc"] == 0 else (False, f"resume rc {rerun['rc']}")
            )
            if finished:
                detail = f"finished all {TRAIN_STEPS} steps before the SIGTERM landed (rc 0); " + detail
            elif not exit_ok:
                detail = f"rc {kill['rc_killed']} after SIGTERM (expected 75, 'pre-empted'); " + detail
            else:
                detail = f"exit 75 with a checkpoint at step {kill['checkpoint_after_term']}; " + detail
            self.record("train-sigterm", index=i, kill=kill, exit_75=exit_ok, rerun=rerun, identical=same,
                        ok=(exit_ok or finished) and same, detail=detail, wall_s=round(time.perf_counter() - start, 2))  # fmt: skip

    # --- corruption: the stage after the damage must refuse it, by name ----------------------

    def corrupt_case(
        self, scenario: str, mode: str, original: Path, pick, runs, codes=(2,), unchanged=None
    ) -> None:
        """Copy `original`, damage one file of it (`pick(copy)` chooses it and the names an error
        may give), run each of `runs` ((label, argv_of(copy)) pairs) and require an exit code in
        `codes`, the damage named, no traceback, and `unchanged()` (if given) still True."""
        copy = self.out / scenario / mode / original.name
        shutil.rmtree(copy.parent, ignore_errors=True)
        copy.parent.mkdir(parents=True)
        shutil.copytree(original, copy, symlinks=True)
        target, names, *value_bytes = pick(copy)
        what = damage(target, mode, self.rng, *value_bytes)
        for label, argv_of in runs:
            start = time.perf_counter()
            res = self.bench.run(f"{scenario}-{mode}-{label}", argv_of(copy))
            text = log_tail(res["log"], 4000)
            named = [n for n in names if n in text]
            traceback = "Traceback" in text
            intact = unchanged is None or unchanged()
            ok = res["rc"] in codes and bool(named) and not traceback and intact
            detail = (
                f"{what}; {label}: rc {res['rc']}, "
                + (f"names {named[0]!r}" if named else f"names none of {names}")
                + ("; printed a traceback" if traceback else "")
                + ("" if intact else "; CHANGED the existing store")
                + f": {text.strip().splitlines()[-1][:240] if text.strip() else ''}"
            )
            self.record(scenario, index=f"{mode}/{label}", rc=res["rc"], named=named, ok=ok, refused=ok,
                        detail=detail, wall_s=round(time.perf_counter() - start, 2))  # fmt: skip

    def demos_finalize(self) -> None:
        ref = self.reference("demos")
        for k in range(FINALIZE_WRITES + 1):
            path = self.out / "demos-finalize" / f"kill-{k}"
            start = time.perf_counter()
            killed = self.bench.run(f"demos-finalize-{k}", self.demos_argv(path), prelude=KILL_IN_FINALIZE,
                                    env={"BENCH_KILL_AT_WRITE": str(k)})  # fmt: skip
            rerun = self.bench.run(f"demos-finalize-{k}-rerun", self.demos_argv(path))
            same, detail = (
                compare_demos(path, ref) if rerun["rc"] == 0 else (False, f"re-run rc {rerun['rc']}")
            )
            was_killed = killed["rc"] == -signal.SIGKILL
            if not was_killed:
                detail = f"the command was not killed at write {k} (rc {killed['rc']}); " + detail
            self.record("demos-finalize", index=k, kill={"at_write": k, "rc_killed": killed["rc"],
                        "signalled": was_killed}, rerun=rerun, identical=same, ok=same and was_killed,
                        detail=detail, wall_s=round(time.perf_counter() - start, 2))  # fmt: skip

    def corrupt_cache(self) -> None:
        self.reference("extract")

        def pick(store: Path):  # a VLM-token chunk: the base run reads those (not the aux features)
            units = sorted(p.name for p in (store / "vl_embs").iterdir() if p.is_dir())
            unit = self.rng.choice(units)
            chunks = sorted(p for p in (store / "vl_embs" / unit).iterdir() if p.name.startswith("c"))
            meta = json.loads((store / "vl_embs" / unit / "zarr.json").read_text())
            width = {"float32": 4, "bfloat16": 2, "float16": 2, "uint16": 2}.get(meta["data_type"])
            return self.rng.choice(chunks), [unit], width

        def argv_of(store: Path) -> list[str]:
            argv = self.train_argv(self.out / "corrupt-cache" / f"run-{store.parent.name}")
            argv[argv.index("--cache") + 1] = str(store)
            # a few epochs (the loader draws each sample once per epoch), so every chunk is read
            argv[argv.index("--steps") + 1] = str(CORRUPT_CACHE_STEPS)
            return argv

        for mode in CORRUPTIONS:
            shutil.rmtree(self.out / "corrupt-cache" / f"run-{mode}", ignore_errors=True)
            self.corrupt_case("corrupt-cache", mode, self.ref_cache, pick, [("train", argv_of)])

    def corrupt_weights(self) -> None:
        self.reference("train")
        from pvi_pipeline.training.checkpoint import last_checkpoint

        def pick(run: Path):
            ck = last_checkpoint(run / "checkpoints")
            return ck.model_file, [str(ck.path.relative_to(run.parent)), "model.safetensors"]

        for mode in CORRUPTIONS:

            def eval_argv(run: Path, mode=mode) -> list[str]:
                argv = self.eval_argv(self.out / "corrupt-weights" / f"eval-{mode}")
                argv[argv.index("--run") + 1] = str(run)
                return argv

            def init_argv(run: Path, mode=mode) -> list[str]:
                tune = self.out / "corrupt-weights" / f"finetune-{mode}"
                shutil.rmtree(tune, ignore_errors=True)
                argv = self.train_argv(tune)
                argv[argv.index("--method") + 1] = "none"
                return [*argv, "--init", str(run)]

            runs = [("eval", eval_argv), ("train --init", init_argv)]
            self.corrupt_case("corrupt-weights", mode, self.ref_run, pick, runs)

    def corrupt_dataset(self) -> None:
        self.reference("extract")

        def pick(dataset: Path):
            files = sorted((dataset / "data").rglob("*.parquet"))
            target = self.rng.choice(files)
            # a fresh store names the file; the store made from the old content says the
            # dataset's identity differs from the one it was made from
            return target, [str(target.relative_to(dataset)), target.name, "identity"]

        for mode in CORRUPTIONS:
            old = self.out / "corrupt-dataset" / f"store-old-{mode}"  # made from the undamaged dataset
            fresh = self.out / "corrupt-dataset" / f"store-new-{mode}"
            shutil.rmtree(old, ignore_errors=True)
            shutil.rmtree(fresh, ignore_errors=True)
            shutil.copytree(self.ref_cache, old)
            before = array_digests(old)

            def onto(store: Path):
                def argv_of(dataset: Path) -> list[str]:
                    argv = self.extract_argv(store)
                    argv[argv.index("--dataset") + 1] = str(dataset)
                    return argv

                return argv_of

            # onto the old store: refused (exit 2), the store untouched; into a new one: the
            # damaged episodes fail by name (exit 1), or the dataset is refused (exit 2)
            runs = [("extract onto its old store", onto(old)), ("extract into a new store", onto(fresh))]
            self.corrupt_case("corrupt-dataset", mode, self.dataset, pick, runs, codes=(1, 2),
                              unchanged=lambda old=old, before=before: array_digests(old) == before)  # fmt: skip


# Run before the CLI in scenario (h): SIGKILL this process at finalize's k-th metadata write.
KILL_IN_FINALIZE = """
import os, signal
from pvi_pipeline.data import lerobot_writer as w

KILL_AT = int(os.environ["BENCH_KILL_AT_WRITE"])
state = {"inside": False, "writes": 0}


def counted(real):
    def write(*args, **kwargs):
        if state["inside"]:
            if state["writes"] == KILL_AT:
                os.kill(os.getpid(), signal.SIGKILL)
            state["writes"] += 1
        return real(*args, **kwargs)
    return write


w.write_json_atomic = counted(w.write_json_atomic)
w.fmt.write_parquet_atomic = counted(w.fmt.write_parquet_atomic)
finalize = w.LeRobotWriter.finalize


def finalize_then_die(self, *args, **kwargs):
    state["inside"] = True
    out = finalize(self, *args, **kwargs)
    if KILL_AT >= state["writes"]:  # after the last write, before the command returns
        os.kill(os.getpid(), signal.SIGKILL)
    return out


w.LeRobotWriter.finalize = finalize_then_die
"""


def damage(path: Path, mode: str, rng: random.Random, value_bytes: int | None = None) -> str:
    """Flip one byte, delete the file or cut it to half; says what was done.

    value_bytes: the file holds little-endian floats of this width: flip the lowest bit of one
    value's lowest byte, a change that leaves a plausible value (only a checksum catches it).
    Otherwise all bits of one byte are flipped."""
    size = path.stat().st_size
    if mode == "flip":
        at = rng.randrange(size)
        if value_bytes:
            at -= at % value_bytes
        with open(path, "r+b") as f:
            f.seek(at)
            byte = f.read(1)[0]
            f.seek(at)
            f.write(bytes([byte ^ (0x01 if value_bytes else 0xFF)]))
        return f"flipped byte {at} of {path.name} ({size} B)"
    if mode == "delete":
        path.unlink()
        return f"deleted {path.name}"
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    return f"truncated {path.name} to {size // 2} of {size} B"


def leases(store: Path) -> list[dict]:
    out = []
    for f in (store / "_ledger" / "leases").glob("*/g*.json"):
        try:
            out.append(json.loads(f.read_text()))
        except (OSError, json.JSONDecodeError):
            pass
    return out


def table(runs: list[dict], scenarios: list[str]) -> str:
    lines = ["| scenario | runs | identical | refused (as expected) | failed |", "|---|---|---|---|---|"]
    for s in scenarios:
        rows = [r for r in runs if r["scenario"] == s]
        if not rows:
            continue
        counted = s.endswith("-pair") or s.startswith("corrupt-")
        refused = str(sum(bool(r.get("refused")) for r in rows)) if counted else "—"
        lines.append(
            f"| {TITLES[s]} | {len(rows)} | {sum(bool(r.get('identical')) for r in rows)} | {refused} | "
            f"{sum(not r.get('ok') for r in rows)} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--kills", type=int, default=5, help="SIGKILLed runs per stage (and SIGTERMs of train)"
    )
    parser.add_argument("--repeats", type=int, default=1, help="runs of each concurrency scenario (a)-(c)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill points")
    parser.add_argument(
        "--out", type=Path, default=Path("/tmp/bench_faults"), help="every output, logs/, faults.json"
    )
    parser.add_argument("--only", nargs="*", choices=SCENARIOS, default=SCENARIOS)
    args = parser.parse_args()
    args.out = args.out.absolute()
    for sub in ["data", "logs", "extract", "train", "eval", "demos", *SCENARIOS]:  # only what we write
        shutil.rmtree(args.out / sub, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    camp = Campaign(args)
    for s in args.only:
        print(f"## {TITLES[s]}", flush=True)
        t0 = time.perf_counter()
        if s in ("extract", "train", "eval", "demos"):
            camp.kills(s)
        elif s == "extract-concurrent":
            camp.extract_concurrent()
        elif s in ("train-pair", "eval-pair"):
            camp.pair(s.split("-")[0])
        elif s == "train-sigterm":
            camp.train_sigterm()
        else:
            getattr(camp, s.replace("-", "_"))()
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    wall = time.perf_counter() - start

    text = table(camp.runs, args.only)
    unkilled = [r for r in camp.runs if r.get("kill") and not r["kill"].get("signalled")]
    print()
    print(text)
    print(
        f"\ntotal wall time {wall / 60:.1f} min ({wall:.0f} s), {len(camp.runs)} runs, kills seeded {args.seed}"
    )
    if unkilled:
        print(f"{len(unkilled)} run(s) finished before their kill point: "
              + ", ".join(f"{r['scenario']} #{r['index']}" for r in unkilled))  # fmt: skip
    result = {
        "kills": args.kills,
        "repeats": args.repeats,
        "seed": args.seed,
        "wall_s": round(wall, 1),
        "sizes": {
            "dataset": {"episodes": DATASET_EPISODES, "length": DATASET_LENGTH, "image": DATASET_IMAGE},
            "train_steps": TRAIN_STEPS,
            "eval": {"task": EVAL_TASK, "episodes": EVAL_EPISODES, "max_steps": EVAL_MAX_STEPS},
            "demos": {"task": DEMOS_TASK, "episodes": DEMOS_EPISODES, "image": DEMOS_IMAGE},
        },
        "reference_wall_s": {k: v["wall_s"] for k, v in camp.refs.items()},
        "table": text,
        "runs": camp.runs,
    }
    (args.out / "faults.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"wrote {args.out / 'faults.json'}")
    sys.exit(1 if any(not r.get("ok") for r in camp.runs) else 0)


if __name__ == "__main__":
    main()
