"""The DVC pipeline as a user runs it: repro on the tiny profile, byte-identical re-runs,
sharing through a local remote, params that must not re-run preprocessing, and code changes that
must re-run exactly the stages running that code.

Every test that changes a project works on its own copy of the reproduced one.
"""

from __future__ import annotations

import copy
import filecmp
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the backport (a test extra)
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("git") is None, reason="git is needed for DVC")]
#: Every stage of dvc.yaml, foreach expanded.
STAGES = {"synth", "preprocess@train", "preprocess@val", "preprocess@test", "maneuvers",
          "pretrain", "train", "evaluate"}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.setdefault("GIT_AUTHOR_NAME", "t")
    env.setdefault("GIT_AUTHOR_EMAIL", "t@example.invalid")
    env.setdefault("GIT_COMMITTER_NAME", "t")
    env.setdefault("GIT_COMMITTER_EMAIL", "t@example.invalid")
    env["DVC_NO_ANALYTICS"] = "1"
    return env


def run(cwd: Path, *cmd: str) -> str:
    res = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f"{' '.join(cmd)} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


def code_folders() -> list[str]:
    """The folders pyproject maps to packages (ssl_lanes/, pipeline/, train/)."""
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    return sorted(set(pyproject["tool"]["setuptools"]["package-dir"].values()))


def make_project(path: Path, **overrides: dict) -> Path:
    """A git+DVC project with this repo's dvc.yaml, params.yaml (tiny profile) and all its code:
    every package folder and pyproject.toml, so a code dependency dvc.yaml names is there."""
    path.mkdir(parents=True)
    for name in ("dvc.yaml", "params.yaml", ".dvcignore", "pyproject.toml"):
        shutil.copy(REPO / name, path / name)
    for code in code_folders():
        shutil.copytree(REPO / code, path / code,
                        ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    params = yaml.safe_load((path / "params.yaml").read_text())
    params["synth"]["profile"] = "tiny"
    params["preprocess"]["shard_size"] = 16  # several shards per split
    params["preprocess"]["workers"] = 2
    params["train"].update(steps=3, batch_size=8, checkpoint_every=2, log_every=1, num_workers=0)
    params["evaluate"].update(batch_size=8, figure_scenes=2)
    for section, values in overrides.items():
        params[section].update(values)
    (path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    run(path, "git", "init", "-q")
    run(path, "dvc", "init", "-q")
    run(path, "dvc", "config", "core.analytics", "false")
    run(path, "git", "add", "-A")
    run(path, "git", "commit", "-qm", "project")
    return path


def tree_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def changed_stages(project: Path) -> set[str]:
    """Stages `dvc status` reports as changed."""
    return set(json.loads(run(project, "dvc", "status", "--json") or "{}"))


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny project after one `dvc repro`; read-only for tests (see `project`)."""
    project = make_project(tmp_path_factory.mktemp("dvc") / "project")
    run(project, "dvc", "repro")
    return project


@pytest.fixture
def project(reproduced: Path, tmp_path: Path) -> Path:
    """A private copy of `reproduced` (git history, DVC cache and outputs) a test may change."""
    copy = tmp_path / "project"
    shutil.copytree(reproduced, copy, symlinks=True)
    return copy


def test_repro_runs_the_whole_pipeline(reproduced: Path) -> None:
    for split in ("train", "val", "test"):
        parts = sorted((reproduced / "data/shards" / split).glob("part-*.parquet"))
        assert parts, split
    for out in ("data/maneuvers/train.parquet", "data/train/model.pt",
                "results/evaluate/forecasts.parquet", "results/evaluate/scenes.png"):
        assert (reproduced / out).is_file(), out
    metrics = json.loads((reproduced / "results/evaluate/metrics.json").read_text())
    assert metrics["param_count"] == 1_842_601 and metrics["num_scenes"] > 0
    assert "minFDE_6" in run(reproduced, "dvc", "metrics", "show")
    assert "up to date" in run(reproduced, "dvc", "status")
    assert (reproduced / "dvc.yaml").read_text() == (REPO / "dvc.yaml").read_text()


def test_pretext_experiment_reruns_only_train_and_evaluate(project: Path) -> None:
    run(project, "git", "add", "-A")
    run(project, "git", "commit", "-qm", "baseline", "--allow-empty")
    out = run(project, "dvc", "exp", "run", "-S", "pretext=d2i", "-n", "d2i")
    ran = {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage")}
    assert ran == {"train", "evaluate"}, out
    table = run(project, "dvc", "exp", "show", "--no-pager", "--md")
    assert "d2i" in table and "minFDE_6" in table


def test_rerun_gives_byte_identical_outputs(reproduced: Path, tmp_path: Path) -> None:
    other = make_project(tmp_path / "again")
    run(other, "dvc", "repro")
    for folder in ("data/synthetic", "data/shards"):
        assert tree_files(reproduced / folder) == tree_files(other / folder), folder


def test_unrelated_param_does_not_rerun_preprocessing(project: Path) -> None:
    params = yaml.safe_load((project / "params.yaml").read_text())
    params["preprocess"]["workers"] = 1  # does not change outputs, so it is not a dependency
    (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert changed_stages(project) == set()
    params["preprocess"]["cross_dist"] = 5.0
    (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert changed_stages(project) == {"preprocess@train", "preprocess@val", "preprocess@test"}


def test_pretrain_reruns_for_its_own_params_only(project: Path) -> None:
    """The mask-pretrained initialiser has its own section: a train, mask or pretext change never
    retrains it; its own section does (`dvc status` lists the stages whose own inputs changed;
    a repro then also re-runs what depends on their outputs)."""
    params = yaml.safe_load((project / "params.yaml").read_text())
    original = copy.deepcopy(params)
    for section, key, value in (("train", "lr", 0.002), ("mask", "ratio", 0.3),
                                ("evaluate", "noise_sigma", 0.2)):
        params[section][key] = value
        (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
        want = {"evaluate"} if section == "evaluate" else {"train"}
        assert changed_stages(project) == want, (section, key)
        params = copy.deepcopy(original)
    params["pretrain"]["seed"] = 1
    (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert changed_stages(project) == {"pretrain"}


def test_final_recipe_and_combined_tasks_run_as_experiments(project: Path) -> None:
    """The paper's final recipe (map encoder from a lane-masking model, 12 rotations) and two
    tasks trained together run through `dvc exp run`, and the recipe's train loads the encoder."""
    run(project, "git", "add", "-A")
    run(project, "git", "commit", "-qm", "baseline", "--allow-empty")
    out = run(project, "dvc", "exp", "run", "-n", "recipe", "-S", "pretrain.steps=2",
              "-S", "train.init_map=pretrain", "-S", "train.rotation=discrete12")
    ran = {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage")}
    assert ran == {"pretrain", "train", "evaluate"}, out
    out = run(project, "dvc", "exp", "run", "-n", "combined", "-S", "pretext=[mask,success]",
              "-S", "train.pretext_weighting=uncertainty")
    ran = {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage")}
    assert ran == {"train", "evaluate"}, out
    table = run(project, "dvc", "exp", "show", "--no-pager", "--md")
    assert "recipe" in table and "combined" in table


def _append(path: Path, text: str = "\n# changed\n") -> None:
    path.write_text(path.read_text() + text)


def test_touching_code_reruns_exactly_the_stages_that_run_it(project: Path) -> None:
    # The test-only helpers: no stage imports them.
    _append(project / "ssl_lanes/testing.py")
    assert changed_stages(project) == set()
    # The CLI and the params/errors/files modules it imports run in every stage.
    for name in ("cli.py", "params.py", "errors.py", "files.py", "__init__.py"):
        path = project / "ssl_lanes" / name
        before = path.read_text()
        _append(path)
        assert changed_stages(project) == STAGES, name
        path.write_text(before)
    # Code of one part of the pipeline re-runs only the stages importing it: the figure code
    # evaluate only; the pretrain module pretrain only; the k-means fit maneuvers only; the label
    # files' module maneuvers, and pretrain, train and evaluate, which import it (the labels
    # reader; all import the trainer).
    for rel, stages in (("train/figure.py", {"evaluate"}), ("train/pretrain.py", {"pretrain"}),
                        ("pipeline/maneuvers/fit.py", {"maneuvers"}),
                        ("pipeline/maneuvers/labels.py", {"maneuvers", "pretrain", "train",
                                                          "evaluate"})):
        before = (project / rel).read_text()
        _append(project / rel)
        assert changed_stages(project) == stages, rel
        (project / rel).write_text(before)
    assert changed_stages(project) == set()


def test_share_through_local_remote(project: Path, tmp_path: Path) -> None:
    remote = tmp_path / "remote"
    run(project, "dvc", "remote", "add", "-f", "-d", "team", str(remote))
    run(project, "git", "add", "-A")
    run(project, "git", "commit", "-qm", "pipeline")
    run(project, "dvc", "push", "--run-cache")
    clone = tmp_path / "clone"
    run(tmp_path, "git", "clone", "-q", str(project), str(clone))
    run(clone, "dvc", "pull")
    assert tree_files(clone / "data/shards") == tree_files(project / "data/shards")
    assert "up to date" in run(clone, "dvc", "status")
    # A teammate can also rebuild from the pushed run-cache without recomputing.
    shutil.rmtree(clone / "data")
    out = run(clone, "dvc", "repro", "--pull")
    assert "Running stage" not in out
    assert filecmp.cmp(clone / "data/shards/train/part-00000.parquet",
                       project / "data/shards/train/part-00000.parquet", shallow=False)


def test_synthetic_argoverse2_runs_end_to_end_with_two_switches(tmp_path: Path) -> None:
    """README "Using Argoverse 2": `synth.format=argoverse2` and `model.num_preds=60` run every
    stage on the synthetic cities in the Argoverse 2 layout (data.format auto picks the adapter;
    maneuver labels at the 6 s endpoint, docs/labels.md)."""
    project = make_project(tmp_path / "av2")
    out = run(project, "dvc", "exp", "run", "-n", "av2", "-S", "synth.format=argoverse2",
              "-S", "model.num_preds=60")
    ran = {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage")}
    assert ran == STAGES, out
    root = project / "data/synthetic"
    assert json.loads((root / "SYNTHETIC.json").read_text())["format"] == "argoverse2"
    assert not (root / "map_files").exists() and any((root / "val").glob("*/scenario_*.parquet"))
    for split in ("train", "val", "test"):
        part = sorted((project / "data/shards" / split).glob("part-*.parquet"))[0]
        meta = pq.read_schema(part).metadata
        assert (meta[b"ssl_lanes.obs_steps"], meta[b"ssl_lanes.future_steps"]) == (b"50", b"60")
    labels = json.loads((project / "results/maneuvers.json").read_text())
    assert labels["train_agreement"] >= 0.8 and labels["val_agreement"] >= 0.8, labels
    metrics = json.loads((project / "results/evaluate/metrics.json").read_text())
    assert metrics["param_count"] == 1_889_041 and metrics["num_scenes"] > 0
    assert "av2" in run(project, "dvc", "exp", "show", "--no-pager", "--md")
