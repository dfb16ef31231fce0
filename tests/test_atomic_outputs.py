"""Stage outputs under kill -9 and concurrent writers: the path always holds the complete old or
the complete new output, a rerun equals an uninterrupted run byte for byte, debris is removed
only when its owner is dead, and a second writer exits with one line naming the first."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ssl_lanes import files as atomic
from ssl_lanes.errors import OutputBusy
from ssl_lanes.files import FAILPOINT_ENV, atomic_folder, output_lock, remove_debris
from ssl_lanes.pipeline.synth.dataset import generate_dataset

#: Runs the CLI in a fresh interpreter; "--no-exchange" first forces the two-rename swap.
_RUNNER = """
import sys
from ssl_lanes import files
if sys.argv[1] == "--no-exchange":
    files._exchange = lambda a, b: False
    del sys.argv[1]
from ssl_lanes.cli import main
sys.exit(main(sys.argv[1:]))
"""


def tree(folder: Path) -> dict[str, bytes] | None:
    """Every file under `folder` by relative path (None when the folder does not exist)."""
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def debris(path: Path) -> list[str]:
    """Entries beside `path` that only a writer of `path` leaves (the lock file is kept)."""
    return sorted(p.name for p in path.parent.iterdir()
                  if p.name.startswith(f".{path.name}.") and p.name != f".{path.name}.lock")


def cli(args: list[str], failpoint: str | None = None, no_exchange: bool = False,
        wait: bool = True) -> subprocess.Popen | subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != FAILPOINT_ENV}
    if failpoint:
        env[FAILPOINT_ENV] = failpoint
    argv = [sys.executable, "-c", _RUNNER, *(["--no-exchange"] if no_exchange else []), *args]
    if not wait:
        return subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)


# --- the mechanism, in-process -----------------------------------------------------------------

def _fill(folder: Path, content: dict[str, str]) -> None:
    for name, text in content.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text)


@pytest.mark.parametrize("exchange", [True, False])
def test_atomic_folder_replaces_old_by_new(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           exchange: bool) -> None:
    if not exchange:
        monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    out = tmp_path / "out"
    _fill(out, {"a.txt": "old", "sub/b.txt": "old", "only-old.txt": "x"})
    with atomic_folder(out) as tmp:
        assert tree(out) == {"a.txt": b"old", "sub/b.txt": b"old", "only-old.txt": b"x"}
        _fill(tmp, {"a.txt": "new", "sub/c.txt": "new"})
    assert tree(out) == {"a.txt": b"new", "sub/c.txt": b"new"}
    assert debris(out) == []


def test_failed_build_leaves_old_output_and_no_temp(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _fill(out, {"a.txt": "old"})
    with pytest.raises(RuntimeError), atomic_folder(out) as tmp:
        _fill(tmp, {"a.txt": "half"})
        raise RuntimeError("worker died")
    assert tree(out) == {"a.txt": b"old"} and debris(out) == []


def test_exchange_is_one_step_on_linux(tmp_path: Path) -> None:
    if not sys.platform.startswith("linux"):
        pytest.skip("renameat2 is Linux-only")
    a, b = tmp_path / "a", tmp_path / "b"
    _fill(a, {"x": "A"})
    _fill(b, {"y": "B"})
    assert atomic._exchange(a, b)
    assert tree(a) == {"y": b"B"} and tree(b) == {"x": b"A"}


@pytest.fixture
def sleeper() -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield proc
    proc.kill()
    proc.wait()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_debris_of_dead_writers_only_is_removed(tmp_path: Path, sleeper: subprocess.Popen
                                                ) -> None:
    out = tmp_path / "out"
    _fill(out, {"a.txt": "current"})
    dead, live = _dead_pid(), sleeper.pid
    for name in (f".out.tmp-{dead}", f".out.tmp-{live}", f".out.old-{dead}"):
        _fill(tmp_path / name, {"f": name})
    (tmp_path / f".out.{dead}.{'0' * 32}.tmp").write_text("half a file")
    (tmp_path / ".outer.tmp-1").mkdir()  # another output's name: not ours to touch
    remove_debris(out)
    assert debris(out) == [f".out.tmp-{live}"]
    assert (tmp_path / ".outer.tmp-1").exists() and tree(out) == {"a.txt": b"current"}


def test_folder_moved_aside_by_a_dead_writer_is_put_back(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _fill(tmp_path / f".out.old-{_dead_pid()}", {"a.txt": "old"})
    _fill(tmp_path / f".out.tmp-{_dead_pid()}", {"a.txt": "new, maybe partial"})
    remove_debris(out)
    assert tree(out) == {"a.txt": b"old"} and debris(out) == []


def test_second_writer_gets_one_line_naming_the_holder(tmp_path: Path) -> None:
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom ssl_lanes.files import output_lock\n"
         f"with output_lock({str(out)!r}):\n    print('held', flush=True)\n    time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputBusy, match=rf"pid {holder.pid} on .*output_lock|pid {holder.pid}"
                           ) as err, output_lock(out):
            pass
        assert str(out) in str(err.value) and "\n" not in str(err.value)
    finally:
        holder.kill()
        holder.wait()
    with output_lock(out):  # the kernel released the dead holder's lock
        pass


# --- the stages, killed ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "root"
    generate_dataset(out, profile="tiny", seed=5, counts={"train": 48, "val": 12, "test": 6},
                     workers=1)
    return out


def _params(folder: Path, text: str) -> str:
    path = folder / f"params-{abs(hash(text))}.yaml"
    path.write_text(text)
    return str(path)


class Stage:
    """One stage's CLI with an 'old' and a 'new' configuration writing the same output path."""

    def __init__(self, name: str, out: Path, old: list[str], new: list[str]) -> None:
        self.name, self.out, self.old, self.new = name, out, old, new

    def reference(self, tmp_path: Path) -> tuple[dict, dict]:
        """(old, new) output trees from uninterrupted runs; leaves the old output in place."""
        for args in (self.new, self.old):
            result = cli(args)
            assert result.returncode == 0, result.stderr
            if args is self.new:
                new = tree(self.out)
        return tree(self.out), new


def _stage(name: str, root: Path, tmp_path: Path) -> Stage:
    if name == "synth":
        out = tmp_path / "synth-root"
        base = ["synth", "--profile", "tiny", "--out", str(out), "--workers", "1", "--train",
                "12", "--val", "4", "--test", "2"]
        return Stage(name, out, [*base, "--seed", "1"], [*base, "--seed", "2"])
    shards = tmp_path / "shards"
    if name == "preprocess":
        def run(size: int) -> list[str]:
            cfg = _params(tmp_path, f"preprocess:\n  shard_size: {size}\n  row_group_size: 4\n")
            return ["--params", cfg, "preprocess", "--split", "train", "--root", str(root),
                    "--out", str(shards), "--workers", "1"]
        return Stage(name, shards / "train", run(8), run(16))
    assert cli(["preprocess", "--root", str(root), "--out", str(shards), "--workers", "1"]
               ).returncode == 0
    labels = tmp_path / "labels"

    def run_maneuvers(figure: bool, seed: int) -> list[str]:
        cfg = _params(tmp_path, f"maneuver_labels:\n  figure: {str(figure).lower()}\n"
                                f"  seed: {seed}\n")
        return ["--params", cfg, "maneuvers", "--shards", str(shards), "--out", str(labels),
                "--root", str(root)]
    return Stage(name, labels, run_maneuvers(False, 1), run_maneuvers(True, 2))


STAGES = ["synth", "preprocess", "maneuvers"]


@pytest.mark.slow
@pytest.mark.parametrize("name", STAGES)
def test_killed_at_each_swap_moment(name: str, root: Path, tmp_path: Path) -> None:
    stage = _stage(name, root, tmp_path)
    old, new = stage.reference(tmp_path)
    assert old != new
    cases = [("folder-built", False, old), ("folder-swapped", False, new),
             ("folder-moved-aside", True, None), ("folder-swapped", True, new)]
    for point, no_exchange, visible in cases:
        killed = cli(stage.new, failpoint=point, no_exchange=no_exchange)
        assert killed.returncode == -signal.SIGKILL, (point, killed.stderr)
        assert tree(stage.out) == visible, point  # complete old, complete new (or, only in the
        # fallback's window, absent with the complete old folder beside it)
        if visible is None:
            (aside,) = stage.out.parent.glob(f".{stage.out.name}.old-*")
            assert tree(aside) == old
        rerun = cli(stage.old)  # the next writer puts things right, then writes its own output
        assert rerun.returncode == 0, rerun.stderr
        assert tree(stage.out) == old and debris(stage.out) == [], point
    assert cli(stage.new).returncode == 0
    assert tree(stage.out) == new


@pytest.mark.slow
@pytest.mark.parametrize("name", STAGES)
def test_killed_at_random_moments(name: str, root: Path, tmp_path: Path) -> None:
    stage = _stage(name, root, tmp_path)
    old, new = stage.reference(tmp_path)
    start = time.monotonic()
    assert cli(stage.old).returncode == 0
    duration = time.monotonic() - start
    rng = random.Random(f"kill-{name}")
    for _ in range(4):
        proc = cli(stage.new, wait=False)
        time.sleep(rng.uniform(0.2, 1.1) * duration)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert tree(stage.out) in (old, new)
    rerun = cli(stage.new)
    assert rerun.returncode == 0, rerun.stderr
    assert tree(stage.out) == new and debris(stage.out) == []


def test_concurrent_preprocess_into_one_output(root: Path, tmp_path: Path) -> None:
    """The second run exits with one line naming the first; the first completes untouched."""
    out = tmp_path / "shards"
    args = ["preprocess", "--split", "val", "--root", str(root), "--out", str(out),
            "--workers", "1"]
    assert cli(args).returncode == 0
    reference = tree(out / "val")
    with output_lock(out / "val"):  # a writer that is in the middle of its run
        second = cli(args)
    assert second.returncode == 2
    (line,) = second.stderr.strip().splitlines()
    assert f"{out / 'val'}: being written by another process (pid {os.getpid()}" in line
    assert tree(out / "val") == reference


def test_train_and_evaluate_take_their_outputs_lock(tmp_path: Path) -> None:
    """A second train into the same train.out, or evaluate into the same folder, stops at once
    with the holder's line, before reading or writing anything."""
    from ssl_lanes.params import EvaluateParams, Params, TrainParams
    from ssl_lanes.train.evaluate import run_evaluate
    from ssl_lanes.train.trainer import run_training

    params = Params(train=TrainParams(out=str(tmp_path / "train")))
    with output_lock(tmp_path / "train" / "checkpoints"), pytest.raises(
            OutputBusy, match=f"pid {os.getpid()}"):
        run_training(params, tmp_path / "no-shards", None, results_dir=tmp_path / "r")
    with output_lock(tmp_path / "eval"), pytest.raises(OutputBusy, match=f"pid {os.getpid()}"):
        run_evaluate(tmp_path / "no-model.pt", tmp_path / "no-shards",
                     EvaluateParams(out=str(tmp_path / "eval")))
    assert sorted(p.name for p in tmp_path.iterdir()) == [".eval.lock", "train"]


@pytest.mark.slow
def test_train_killed_at_random_moments(root: Path, tmp_path: Path) -> None:
    """Killed anywhere, train leaves a loadable checkpoint (or none) and a complete model.pt (or
    none); the runs after the kills resume, leave no debris, and end with the weights of an
    uninterrupted run."""
    import torch
    import yaml

    from ssl_lanes.train.predict import load_model

    shards = tmp_path / "shards"
    assert cli(["preprocess", "--split", "train", "val", "--root", str(root), "--out",
                str(shards), "--workers", "1"]).returncode == 0

    def args(out: Path) -> list[str]:
        cfg = tmp_path / f"{out.name}.yaml"
        cfg.write_text(yaml.safe_dump({
            "preprocess": {"out": str(shards)}, "maneuver_labels": {"out": str(tmp_path / "none")},
            "pretrain": {"out": str(tmp_path / "none")},
            "train": {"out": str(out), "steps": 12, "batch_size": 4, "checkpoint_every": 1,
                      "log_every": 1, "num_workers": 0, "threads": 1}}))
        return ["--params", str(cfg), "train", "--results", str(tmp_path / f"{out.name}-live")]

    start = time.monotonic()
    assert cli(args(tmp_path / "straight")).returncode == 0
    duration = time.monotonic() - start
    out = tmp_path / "killed"
    rng = random.Random("kill-train")
    for _ in range(3):
        proc = cli(args(out), wait=False)
        time.sleep(rng.uniform(0.3, 0.9) * duration)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        ckpt = out / "checkpoints" / "last.pt"
        if ckpt.exists():
            assert torch.load(ckpt, weights_only=True)["step"] >= 1
        if (out / "model.pt").exists():
            load_model(out / "model.pt")
    final = cli(args(out))
    assert final.returncode == 0, final.stderr
    assert debris(out / "model.pt") == [] and debris(out / "checkpoints" / "last.pt") == []
    want, got = load_model(tmp_path / "straight" / "model.pt"), load_model(out / "model.pt")
    for (name, a), b in zip(want.state_dict().items(), got.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_atomic_file_streams_then_commits_or_aborts(tmp_path: Path) -> None:
    """The streaming writers' helper (shards): the target keeps its old bytes until commit, an
    abort leaves nothing, and a killed writer's temp is debris the next writer removes."""
    target = tmp_path / "part-00000.parquet"
    target.write_bytes(b"old")
    f = atomic.AtomicFile(target)
    f.file.write(b"new, ")
    f.file.write(b"in parts")
    assert target.read_bytes() == b"old" and f.tmp.parent == tmp_path
    assert f.commit() == target and target.read_bytes() == b"new, in parts"
    g = atomic.AtomicFile(target)
    g.file.write(b"half")
    g.abort()
    assert target.read_bytes() == b"new, in parts" and debris(target) == []
    dead = tmp_path / f".part-00000.parquet.{_dead_pid()}.{'a' * 32}.tmp"
    dead.write_bytes(b"killed mid-write")
    remove_debris(target)
    assert debris(target) == []
