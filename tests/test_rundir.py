"""The run-directory decision (stqe/rundir.py) and the rules of issue 27 it carries out.

- :func:`stqe.rundir.decide`, table-driven: every row of its table (CASES).
- :func:`stqe.rundir.gather` reads, never writes (the tree is hashed before and after).
- Finished is final (C20, C5b), through ``stqe train --resume`` and ``run_one``.
- Check everything, then change anything (C11/C13, C16, C17, T14, S22, S29).
- config.json is the truth (C3, C6/C6b); reading never writes (R13/E10/C9b).

Every refusal is checked to leave the run directories byte-identical (:func:`tree`).
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from stqe.cli import main
from stqe.errors import StqeError
from stqe.experiments.runner import run_one
from stqe.rundir import Facts, checkpoint_conflicts, decide, gather, resume_config
from stqe.status import read_status

# ================================================================== decide(): the whole table
CFG: dict[str, Any] = {"algo": "sac", "run": {"steps": 100}}

#: id -> (Facts keyword arguments, action, regex the reason must match)
CASES: dict[str, tuple[dict[str, Any], str, str]] = {
    "nothing there": ({"steps": 100}, "start", r"^$"),
    "unreadable file": (
        {"steps": 100, "config": CFG, "problem": "'x/status.json' is not a readable status"},
        "refuse",
        r"status\.json",
    ),
    "running elsewhere": (
        {"steps": 100, "config": CFG, "status": "running", "locked": True},
        "busy",
        r"running in another process",
    ),
    "lock held, status finished": (
        {"steps": 100, "config": CFG, "status": "finished", "env_step": 100, "locked": True},
        "busy",
        r"running in another process",
    ),
    "another config": (
        {"steps": 100, "config": CFG, "conflicts": ("utd=2 (the run has utd=1)",)},
        "refuse",
        r"another config: utd=2",
    ),
    "outputs but no config.json": (
        {"steps": 100, "outputs": True},
        "refuse",
        r"no config\.json",
    ),
    "finished, nothing to do": (
        {"steps": 100, "config": CFG, "status": "finished", "env_step": 100, "checkpoint": True},
        "skip",
        r"already finished at env step 100; nothing to do",
    ),
    "C20 finished without checkpoint": (
        {"steps": 100, "config": CFG, "status": "finished", "env_step": 100},
        "skip",
        r"nothing to do",
    ),
    "finished, steps grew": (
        {"steps": 200, "config": CFG, "status": "finished", "env_step": 100, "checkpoint": True},
        "resume",
        r"^$",
    ),
    "C20 finished, steps grew, no checkpoint": (
        {"steps": 200, "config": CFG, "status": "finished", "env_step": 100},
        "refuse",
        r"finished at env step 100 and has no checkpoint\.pt .* cannot continue to 200 steps"
        r".*--restart",
    ),
    "C5b steps below the step reached": (
        {"steps": 50, "config": CFG, "status": "finished", "env_step": 100, "checkpoint": True},
        "refuse",
        r"steps=50 is below env step 100, which .* reached \(status\.json\)",
    ),
    "C5b also when interrupted": (
        {"steps": 50, "config": CFG, "status": "interrupted", "env_step": 80, "checkpoint": True},
        "refuse",
        r"below env step 80",
    ),
    "interrupted with checkpoint": (
        {"steps": 100, "config": CFG, "status": "interrupted", "env_step": 40, "checkpoint": True},
        "resume",
        r"^$",
    ),
    "failed with checkpoint": (
        {"steps": 100, "config": CFG, "status": "failed", "env_step": 40, "checkpoint": True},
        "resume",
        r"^$",
    ),
    "config only (killed before its first checkpoint)": (
        {"steps": 100, "config": CFG},
        "restart",
        r"has no checkpoint yet; starting it again from step 0",
    ),
    "interrupted, checkpoint lost": (
        {"steps": 100, "config": CFG, "status": "interrupted", "env_step": 40, "outputs": True},
        "restart",
        r"interrupted at env step 40, but its checkpoint\.pt is missing",
    ),
    "model.pt, no status, no checkpoint": (
        {"steps": 100, "config": CFG, "model": True, "outputs": True},
        "refuse",
        r"holds the model\.pt of a finished segment but no checkpoint\.pt \(status: none\)",
    ),
    "extended, interrupted, checkpoint lost": (
        {"steps": 200, "config": CFG, "status": "interrupted", "env_step": 150, "model": True},
        "refuse",
        r"finished segment .*--restart",
    ),
    "--restart of a finished run": (
        {"steps": 100, "config": CFG, "status": "finished", "env_step": 100, "restart": True},
        "restart",
        r"as asked \(--restart\)",
    ),
    "--restart does not override busy": (
        {"steps": 100, "config": CFG, "status": "running", "locked": True, "restart": True},
        "busy",
        r"running",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_decide(case: str) -> None:
    facts, action, reason = CASES[case]
    d = decide(Facts(**facts))
    assert d.action == action, d
    assert re.search(reason, d.reason), d.reason


# ======================================================================== helpers: real runs
BASE = [
    *("--warmup", "5", "--eval-episodes", "1", "--probe-episodes", "0", "--eval-every", "1000"),
    *("--critic-hidden", "8", "--actor-hidden", "8", "--no-plots", "--no-progress"),
    *("--device", "cpu", "--threads", "1", "--precision", "fp32", "--batch-size", "4"),
    *("--buffer-size", "1000"),
]


def tree(root: Path) -> dict[str, Any]:
    """Every path under ``root``: a file's sha256, mode and mtime; a directory's mode."""
    out: dict[str, Any] = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        key = str(p.relative_to(root))
        if p.is_file() and not p.is_symlink():
            out[key] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_mode, st.st_mtime_ns)
        else:
            out[key] = ("dir" if p.is_dir() else "other", st.st_mode)
    return out


def _train(out: Path, name: str, *extra: str) -> Path:
    assert main(["train", "--algo", "sac", "--out", str(out), "--name", name, *BASE, *extra]) == 0
    return out / name


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Finished tiny SAC runs (40 env steps; checkpoint.pt at step 0, the last episode end):
    ``a`` (seed 0) and ``b`` (seed 1, utd 2)."""
    out = tmp_path_factory.mktemp("finished")
    a = _train(out, "a", "--steps", "40", "--seed", "0")
    b = _train(out, "b", "--steps", "40", "--seed", "1", "--utd", "2")
    return {"a": a, "b": b}


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _one_error(rc: int, err: str, needle: str) -> str:
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stqe: error: "), err
    assert re.search(needle, lines[0]), (needle, lines[0])
    return lines[0]


def _edit_checkpoint(run: Path, edit: Any) -> None:
    path = run / "checkpoint.pt"
    data = torch.load(path, map_location="cpu", weights_only=True)
    edit(data)
    torch.save(data, path)


def _edit_json(path: Path, edit: Any) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=2))


def _interrupted(run: Path) -> None:
    """Make a finished copy look killed at step 30 (status "running", nobody holds the lock)."""
    _edit_json(run / "status.json", lambda st: st.update(status="running", env_step=30))


# ============================================================================ gather reads only
def test_gather_reads_only(finished: dict[str, Path], tmp_path: Path) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    _interrupted(run)
    before = tree(run)
    facts = gather(run, 80)
    assert (facts.status, facts.env_step, facts.checkpoint, facts.locked) == (
        "interrupted",
        30,
        True,
        False,
    )
    assert decide(facts).action == "resume"
    assert tree(run) == before


def test_reading_a_dead_running_status_opens_no_file_for_writing(
    finished: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """R13: read_status of a status that says running opens .lock read-only (so it works on
    read-only directories; the tests run as root, where chmod would not show it)."""
    import builtins

    import stqe.status

    run = _copy(finished["a"], tmp_path / "run")
    _interrupted(run)
    modes: list[str] = []

    def spy(file: Any, mode: str = "r", *a: Any, **kw: Any) -> Any:
        modes.append(mode)
        return builtins.open(file, mode, *a, **kw)

    monkeypatch.setattr(stqe.status, "open", spy, raising=False)
    before = tree(run)
    st = read_status(run)
    assert st is not None and st["status"] == "interrupted"
    assert modes and all(set(m) <= {"r", "b"} for m in modes), modes
    assert tree(run) == before


def _read_only(root: Path) -> None:
    for p in [root, *root.rglob("*")]:
        p.chmod(0o555 if p.is_dir() else 0o444)


@pytest.mark.parametrize("command", ["report", "eval", "resume-finished", "resume-refused"])
def test_read_only_run_directories(
    command: str,
    finished: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """R13 / E10 / C9b: report, eval and --resume (to its decision) on a read-only run whose
    status says running (a killed run) or finished: no crash, nothing written."""
    run = _copy(finished["a"], tmp_path / "run")
    if command != "resume-finished":
        _interrupted(run)
    _read_only(run)
    before = tree(run)
    argv = {
        "report": ["report", str(run), "--out", str(tmp_path / "report")],
        "eval": ["eval", str(run), "--episodes", "1", "--device", "cpu"],
        "resume-finished": ["train", "--resume", str(run), "--no-progress"],
        "resume-refused": ["train", "--resume", str(run), "--steps", "20", "--no-progress"],
    }[command]
    rc, out, err = _cli(argv, capsys)
    if command == "resume-refused":
        _one_error(rc, err, r"steps=20 is below env step 30")
    else:
        assert rc == 0, err
    if command == "resume-finished":
        assert out.strip().splitlines() == [f"stqe: {run} already finished at env step 40; "
                                            "nothing to do"]  # fmt: skip
    assert tree(run) == before


# ========================================================================= finished is final
@pytest.mark.parametrize("checkpoint", [True, False])
def test_c20_resume_of_a_finished_run_is_nothing_to_do(
    checkpoint: bool, finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    if not checkpoint:  # a fresh clone: checkpoints are git-ignored
        (run / "checkpoint.pt").unlink()
    before = tree(run)
    rc, out, err = _cli(["train", "--resume", str(run), "--no-progress"], capsys)
    assert rc == 0 and err == "", err
    assert out.strip().splitlines() == [
        f"stqe: {run} already finished at env step 40; nothing to do"
    ]
    assert tree(run) == before


def test_c20_extending_a_finished_run_without_checkpoint_is_refused(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    (run / "checkpoint.pt").unlink()
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), "--steps", "80", "--no-progress"], capsys)
    hint = re.escape(f"`stqe train --resume {run} --restart`")
    _one_error(rc, err, rf"finished at env step 40 and has no checkpoint\.pt.*{hint}")
    assert tree(run) == before


@pytest.mark.parametrize("checkpoint", [True, False])
def test_c5b_steps_below_the_step_reached_is_refused(
    checkpoint: bool, finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The checkpoint is at step 0 (the last episode end), the run reached 40: --steps 20 used
    to pass the checkpoint's guard and shrink the finished run."""
    run = _copy(finished["a"], tmp_path / "run")
    if not checkpoint:
        (run / "checkpoint.pt").unlink()
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), "--steps", "20", "--no-progress"], capsys)
    _one_error(rc, err, r"steps=20 is below env step 40, which .* reached \(status\.json\)")
    assert tree(run) == before


def test_restart_by_name_retrains_a_finished_run(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    (run / "checkpoint.pt").unlink()
    rc, _, err = _cli(["train", "--resume", str(run), "--restart", "--steps", "30"], capsys)
    assert rc == 0, err
    assert "starting again from step 0, as asked (--restart)" in err
    st = read_status(run)
    assert st is not None and (st["status"], st["env_step"]) == ("finished", 30)
    assert json.loads((run / "config.json").read_text())["run"]["steps"] == 30


def test_restart_needs_resume(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _cli(["train", "--restart", "--out", str(tmp_path / "o"), *BASE], capsys)
    _one_error(rc, err, r"--restart goes with --resume")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("checkpoint", [True, False])
def test_sweep_run_one_never_clears_a_finished_run(
    checkpoint: bool, finished: dict[str, Path], tmp_path: Path
) -> None:
    """run_one (every sweep backend) of a finished run whose steps grew: resumed from its
    checkpoint, or, without one, failed with the reason and left as it was."""
    run = _copy(finished["a"], tmp_path / "run")
    if not checkpoint:
        (run / "checkpoint.pt").unlink()
    cfg = json.loads((run / "config.json").read_text())
    cfg["run"]["steps"] = 60
    before = tree(run)
    res = run_one(str(run), cfg, 1, tensorboard=False)
    if checkpoint:
        assert (res["status"], res["action"], res["env_step"]) == ("finished", "resumed", 60)
        return
    assert (res["status"], res["action"]) == ("failed", "none"), res
    assert "has no checkpoint.pt" in res["reason"], res
    assert tree(run) == before


def test_sweep_plan_fails_a_finished_run_that_cannot_grow(tmp_path: Path) -> None:
    """The sweep's plan: a finished run without checkpoint whose steps grew is failed with the
    reason (never handed out to be cleared and restarted); its directory is untouched."""
    from stqe.experiments.spec import from_flags
    from stqe.experiments.sweep import Sweep

    spec = from_flags(["sac"], None, "0", tmp_path / "sweep", {"steps": 60, "warmup": 5})
    run = tmp_path / "sweep" / spec.runs[0].run_dir
    run.mkdir(parents=True)
    old = spec.runs[0].config().to_dict()
    old["run"]["steps"] = 40
    (run / "config.json").write_text(json.dumps(old))
    (run / "status.json").write_text(json.dumps({"status": "finished", "env_step": 40}))
    (run / "model.pt").write_bytes(b"weights")
    before = tree(tmp_path)
    sweep = Sweep(spec)
    (state,) = sweep.plan()
    assert state.refused and state.status == "failed", state
    assert "finished at env step 40 and has no checkpoint.pt" in state.reason
    assert sweep.todo() == []
    assert tree(tmp_path) == before


# ================================================================ check everything, then change
def test_c11_restart_checks_the_env_before_deleting_logs(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    _interrupted(run)  # killed before its first checkpoint: logs, no checkpoint, no model
    (run / "checkpoint.pt").unlink()
    (run / "model.pt").unlink()
    _edit_json(run / "config.json", lambda c: c["run"].update(env="NoSuchEnv-v0"))
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), "--no-progress"], capsys)
    line = _one_error(rc, err, r"unknown environment id 'NoSuchEnv-v0'")
    assert "--resume" not in line  # no hint to run the command that just failed
    assert tree(run) == before


def test_c13_checkpoint_that_is_a_directory_is_refused_first(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    _interrupted(run)
    (run / "checkpoint.pt").unlink()
    (run / "checkpoint.pt").mkdir()
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), "--no-progress"], capsys)
    _one_error(rc, err, r"checkpoint\.pt' is not a regular file")
    assert tree(run) == before


def test_c16_refused_group_resume_names_field_and_run(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = _copy(finished["a"], tmp_path / "a"), _copy(finished["b"], tmp_path / "b")
    before = tree(tmp_path)
    argv = ["train", "--resume", str(a), str(b), "--steps", "80", "--no-progress"]
    rc, _, err = _cli(argv, capsys)
    _one_error(rc, err, rf"share one config but the seed: '{b}' has utd=2, '{a}' has utd=1")
    assert tree(tmp_path) == before


def test_c17_the_same_run_twice_is_refused_as_a_duplicate(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    _interrupted(run)
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), str(run), "--no-progress"], capsys)
    _one_error(rc, err, r"is listed twice in --resume")
    assert tree(run) == before and not (run / "error.log").exists()


def test_t14_seeds_with_compile_refused_before_any_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "runs"
    argv = ["train", "--out", str(out), "--seeds", "0-1", "--compile", "--steps", "10", *BASE]
    rc, _, err = _cli(argv, capsys)
    _one_error(rc, err, r"compile is not supported with several seeds")
    assert not out.exists()


def test_s22_sweep_without_ray_creates_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    out = tmp_path / "sweep"
    argv = ["sweep", "--algos", "sac", "--out", str(out), "--backend", "ray", "--steps", "10"]
    rc, _, err = _cli([*argv, "--warmup", "5"], capsys)
    _one_error(rc, err, r"pip install 'stqe\[ray\]'")
    assert not out.exists()


def test_s29_sweep_env_module_that_does_not_import_creates_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sweep"
    argv = ["sweep", "--algos", "sac", "--envs", "no_such_stqe_module:Foo-v0", "--out", str(out)]
    rc, _, err = _cli(argv, capsys)
    _one_error(rc, err, r"its module 'no_such_stqe_module' does not import")
    assert not out.exists()


# ======================================================================= config.json is truth
def test_c3_another_algorithms_checkpoint_is_refused(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    _interrupted(run)
    _edit_checkpoint(run, lambda d: d["config"].update(algo="aqe"))
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), "--no-progress"], capsys)
    _one_error(rc, err, r"holds a aqe run, but .*config\.json' is a sac run")
    assert tree(run) == before


@pytest.mark.parametrize(
    ("field", "value"), [("utd", 7), ("lr", 0.5), ("critic_hidden", [16]), ("seed", 9)]
)
def test_c6_hand_edited_config_is_refused_with_the_fields(
    field: str,
    value: Any,
    finished: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from stqe.config import field_sections

    run = _copy(finished["a"], tmp_path / "run")
    _interrupted(run)
    sec = field_sections()[field]
    _edit_json(run / "config.json", lambda c: c[sec].update({field: value}))
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), "--no-progress"], capsys)
    _one_error(rc, err, rf"differs from its checkpoint\.pt in {field} \(config\.json .*--restart")
    assert tree(run) == before


def test_c6b_steps_and_threads_come_from_config_json(finished: dict[str, Path]) -> None:
    ck = json.loads((finished["a"] / "config.json").read_text())
    disk = json.loads(json.dumps(ck))
    disk["run"].update(steps=400, threads=2, device="cpu")
    assert checkpoint_conflicts(disk, ck) == []
    cfg = resume_config(finished["a"] / "checkpoint.pt", ck, threads=None)
    assert (cfg.run.steps, cfg.run.threads) == (40, 1)  # the file beside it (unedited)
    assert resume_config(finished["a"] / "checkpoint.pt", ck, threads=3).run.threads == 3


# ========================================================================== files are data
MARKER_MODULE = "import pathlib\npathlib.Path(__file__).with_name('MARKER').write_text('ran')\n"


@pytest.fixture
def marker_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A module on sys.path that writes MARKER beside itself when imported."""
    folder = tmp_path / "mods"
    folder.mkdir()
    (folder / "stqe_marker_mod.py").write_text(MARKER_MODULE)
    monkeypatch.syspath_prepend(str(folder))
    sys.modules.pop("stqe_marker_mod", None)
    return folder / "MARKER"


@pytest.mark.parametrize("how", ["eval model.pt", "load model.pt", "load run", "resume"])
def test_x7_module_env_ids_in_files_import_nothing(
    how: str,
    marker_module: Path,
    finished: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import stqe

    run = _copy(finished["a"], tmp_path / "run")
    bad = "stqe_marker_mod:Foo-v0"
    for name in ("model.pt", "checkpoint.pt"):
        path = run / name
        data = torch.load(path, map_location="cpu", weights_only=True)
        data["config"]["run"]["env"] = bad
        torch.save(data, path)
    _edit_json(run / "config.json", lambda c: c["run"].update(env=bad))
    _interrupted(run)
    needle = r"names the environment 'stqe_marker_mod:Foo-v0', a module:Name id"
    if how.startswith("load"):
        with pytest.raises(StqeError, match=needle):
            stqe.load(run / "model.pt" if how == "load model.pt" else run)
    else:
        argv = (
            ["eval", str(run / "model.pt"), "--device", "cpu"]
            if how == "eval model.pt"
            else ["train", "--resume", str(run), "--no-progress"]
        )
        rc, _, err = _cli(argv, capsys)
        line = _one_error(rc, err, needle)
        assert "model.pt" in line or "config.json" in line, line
    assert not marker_module.exists()


def test_x7_this_module_prints_nothing(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(finished["a"], tmp_path / "run")
    path = run / "model.pt"
    data = torch.load(path, map_location="cpu", weights_only=True)
    data["config"]["run"]["env"] = "this:Foo-v0"
    torch.save(data, path)
    sys.modules.pop("this", None)
    rc, out, err = _cli(["eval", str(path), "--device", "cpu"], capsys)
    _one_error(rc, err, r"'this:Foo-v0'")
    assert "Zen of Python" not in out and "this" not in sys.modules


def test_x7_the_user_may_pass_the_id(
    finished: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--env with --resume confirms the run's own id; another id is refused."""
    run = _copy(finished["a"], tmp_path / "run")
    argv = ["train", "--resume", str(run), "--env", "MountainCarContinuous-v0"]
    rc, _, err = _cli([*argv, "--no-progress"], capsys)
    _one_error(rc, err, r"--env MountainCarContinuous-v0 is not the env of")
    rc, out, err = _cli(["train", "--resume", str(run), "--env", "Pendulum-v1"], capsys)
    assert rc == 0 and "nothing to do" in out, err


@pytest.mark.parametrize(
    ("file", "key", "value"),
    [
        ("model.pt", "agent", None),
        ("model.pt", "config", None),
        ("model.pt", "obs_dim", "3"),
        ("model.pt", "config", [1, 2]),
        ("checkpoint.pt", "replay", None),
        ("checkpoint.pt", "counters", None),
        ("checkpoint.pt", "log_rows", 5),
    ],
)
def test_a18_valid_tag_missing_or_mistyped_key(
    file: str,
    key: str,
    value: Any,
    finished: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import stqe

    run = _copy(finished["a"], tmp_path / "run")
    path = run / file
    data = torch.load(path, map_location="cpu", weights_only=True)
    if value is None:
        del data[key]
    else:
        data[key] = value
    torch.save(data, path)
    needle = rf"'{path}' is damaged: key '{key}'"
    with pytest.raises(StqeError, match=needle):
        stqe.load(path)
    rc, _, err = _cli(["eval", str(path), "--device", "cpu"], capsys)
    _one_error(rc, err, needle)


def test_a18_bad_config_inside_a_model_names_the_file(
    finished: dict[str, Path], tmp_path: Path
) -> None:
    import stqe

    run = _copy(finished["a"], tmp_path / "run")
    path = run / "model.pt"
    data = torch.load(path, map_location="cpu", weights_only=True)
    data["config"]["optim"]["utd"] = "two"
    torch.save(data, path)
    with pytest.raises(StqeError, match=r"is damaged: key 'config': utd must be an integer"):
        stqe.load(path)


# ======================================================================== mistyped JSON files
@pytest.mark.parametrize(
    ("file", "edit", "needle"),
    [
        ("status.json", {"env_step": "40"}, r"status\.json': env_step must be a non-negative"),
        ("status.json", {"status": 3}, r"status\.json': status must be one of"),
        ("config.json", {"run": {"steps": "x"}}, r"config\.json' is not a valid config: steps"),
        ("config.json", {"optim": 3}, r"config\.json' is not a valid config: config section"),
    ],
)
def test_r15_r16_wrong_typed_values_name_the_file(
    file: str,
    edit: dict[str, Any],
    needle: str,
    finished: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    run = _copy(finished["a"], tmp_path / "run")

    def change(d: dict[str, Any]) -> None:
        for k, v in edit.items():
            if isinstance(v, dict) and isinstance(d.get(k), dict):
                d[k].update(v)
            else:
                d[k] = v

    _edit_json(run / file, change)
    before = tree(run)
    rc, _, err = _cli(["train", "--resume", str(run), "--no-progress"], capsys)
    _one_error(rc, err, needle)
    assert tree(run) == before


# ============================================================================== module rules
def _top_level_imports(module: str) -> set[str]:
    import ast

    import stqe

    path = Path(stqe.__file__).parent / (module.removeprefix("stqe.").replace(".", "/") + ".py")
    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_rundir_imports_no_torch_at_module_level() -> None:
    """stqe.rundir and what it imports at module level (config, status, errors) stay in the
    torch-free column: the sweep's plan and reports use them."""
    todo, seen = ["stqe.rundir"], set()
    while todo:
        mod = todo.pop()
        seen.add(mod)
        for name in _top_level_imports(mod):
            assert not name.startswith("torch"), (mod, name)
            if name.startswith("stqe.") and name not in seen:
                todo.append(name)
    assert {"stqe.config", "stqe.status"} <= seen


def test_resume_threads_reach_torch_before_the_trainer_is_built(
    finished: dict[str, Path], tmp_path: Path
) -> None:
    from stqe.trainer import Trainer

    run = _copy(finished["a"], tmp_path / "run")
    before = torch.get_num_threads()
    try:
        trainer = Trainer.resume(run, threads=2, tensorboard=False)
        assert trainer.cfg.run.threads == 2 and torch.get_num_threads() == 2
        trainer.continue_to(60)
        assert json.loads((run / "config.json").read_text())["run"]["threads"] == 2
        trainer.close()
    finally:
        torch.set_num_threads(before)


# ========================================================= one name for a run directory's env
NAMING_ENV = """
from gymnasium.envs.registration import register

register(
    "NamingEnv-v0",
    entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv",
    max_episode_steps=200,
)
"""


class _Built(StqeError):
    """Raised by the stand-ins below once they have seen the name they were given."""


def _names(env: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """The env part of the name each of the four places gives a run of ``env``: ``stqe train``'s
    default ``--name``, a seed group's, the API's video prefix and the sweep's ``<env>``."""
    import gymnasium.wrappers

    import stqe
    import stqe.trainer
    from stqe.experiments.spec import from_flags
    from stqe.multiseed import seed_group

    seen: list[str] = []

    def trainer(cfg: Any, run_dir: Path, **_: Any) -> None:
        seen.append(Path(run_dir).name)
        raise _Built("stop")

    def recorder(_env: Any, _dir: str, name_prefix: str, **_: Any) -> None:
        seen.append(name_prefix)
        raise _Built("stop")

    out = tmp_path / f"runs-{len(list(tmp_path.iterdir()))}"
    names: dict[str, str] = {}
    with monkeypatch.context() as m:
        m.setattr(stqe.trainer, "Trainer", trainer)
        assert main(["train", "--algo", "sac", "--env", env, "--out", str(out)]) == 2
        names["train"] = seen.pop()
        with pytest.raises(_Built):
            seed_group("sac", env, [0], lambda name, _: out / name, {})
        names["seed group"] = seen.pop()
    model = stqe.SAC(env, buffer_size=1000)
    with monkeypatch.context() as m:
        m.setattr(gymnasium.wrappers, "RecordVideo", recorder)
        with pytest.raises(_Built):
            model.record_video(out / "video")
    model.close()
    names["api video"] = seen.pop() + "_s0"
    label, env_dir, seed_dir = from_flags(["sac"], [env], "0", out).runs[0].run_dir.split("/")
    names["sweep"] = f"{label}_{env_dir}_{seed_dir}"
    return names


def test_train_seed_groups_api_and_sweep_name_an_env_alike(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`mod:Env-v0` ids: every place follows the sweep's rule (characters other than letters,
    digits, `_ . + -` become `-`); registered ids keep today's names."""
    (tmp_path / "stqe_naming_env.py").write_text(NAMING_ENV)
    monkeypatch.syspath_prepend(str(tmp_path))
    mod = _names("stqe_naming_env:NamingEnv-v0", tmp_path, monkeypatch)
    assert set(mod.values()) == {"sac_stqe_naming_env-NamingEnv-v0_s0"}, mod
    plain = _names("Pendulum-v1", tmp_path, monkeypatch)
    assert set(plain.values()) == {"sac_Pendulum-v1_s0"}, plain


def test_env_component_keeps_names_without_unsafe_characters() -> None:
    from stqe.experiments.spec import run_dir_name, sanitize
    from stqe.rundir import env_component, run_name

    for env in ("Pendulum-v1", "ALE/Pong-v5", "ns/Env-v0", "Hopper-v5", "MountainCarContinuous-v0"):
        assert env_component(env) == env.replace("/", "-") == sanitize(env)
    assert env_component("mod:Env-v0") == "mod-Env-v0" and env_component("...") == "env"
    assert run_name("aqe", "ALE/Pong-v5", 3) == "aqe_ALE-Pong-v5_s3"
    assert run_dir_name("aqe", "mod:Env-v0", 3) == "aqe/mod-Env-v0/s3"
