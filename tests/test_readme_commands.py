"""The README's commands work on a clone with nothing beside it (no ../shared, no $JSOFT_MOCAP).

Every command of README.md (its ```bash blocks, the pipeline block and inline `python -m ...`) is parsed
by the program it names, so an unknown stage, module or option fails here. A copy of the repository
(the files git knows, in a temporary folder) then runs the commands a new user runs first, with small
arguments where they take the same code path: `motion` on a shipped clip, `export` and `demo --bench` on
a tiny untrained run of the default body; the quick start itself (`all`, quick config) is `slow`.
"""
from __future__ import annotations

import argparse
import os
import re
import runpy
import shlex
import shutil
import signal
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
SHELL_BUILTINS = {"export"}  # lines of the several-hosts example that set the environment


def shell_commands(block: str) -> list[list[str]]:
    """The commands of a shell block: continuation lines joined, comments dropped, `a && b` split,
    optional `[--opt VALUE]` groups kept without their brackets."""
    out = []
    for line in block.replace("\\\n", " ").splitlines():
        line = re.sub(r"\[(--[^\]]*)\]", r"\1", line)  # [--port 8080] -> --port 8080
        command: list[str] = []
        for t in shlex.split(line, comments=True) + ["&&"]:
            if t == "&&":
                if command and command[0] not in SHELL_BUILTINS:
                    out.append(command)
                command = []
            elif t:
                command.append(t)
    return out


def readme_commands() -> list[list[str]]:
    blocks = re.findall(r"^```(\w*)\n(.*?)^```", README, re.S | re.M)
    commands = [c for lang, body in blocks if lang in ("bash", "") for c in shell_commands(body)]
    inline = [shlex.split(m) for m in re.findall(r"`(python -m [^`]+)`", README)]
    unique = {tuple(c): None for c in commands + inline}
    return [list(c) for c in unique]


COMMANDS = readme_commands()


def readme_command(*prefix: str) -> list[str]:
    """The README's first command that starts with `prefix` (so the test runs what the README says)."""
    for c in COMMANDS:
        if c[:len(prefix)] == list(prefix):
            return c
    raise AssertionError(f"README.md has no command starting with {' '.join(prefix)!r}")


class _Parsed(Exception):
    pass


def parse_only(module: str, args: list[str]) -> argparse.Namespace:
    """Run `python -m module args` in this process up to its argument parsing, then stop: argparse's
    own error (an unknown stage or option) fails the test."""
    original = argparse.ArgumentParser.parse_args

    def parse(self, argv=None, namespace=None):
        raise _Parsed(original(self, argv, namespace))

    argv, sigterm = sys.argv, signal.getsignal(signal.SIGTERM)
    argparse.ArgumentParser.parse_args = parse
    sys.argv = [module] + args
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # runpy: the module was imported before
            runpy.run_module(module, run_name="__main__", alter_sys=True)
    except _Parsed as done:
        return done.args[0]
    except SystemExit as err:
        raise AssertionError(f"`python -m {module} {' '.join(args)}` does not parse (exit {err.code})") from None
    except ImportError as err:
        raise AssertionError(f"`python -m {module}`: {err}") from None
    finally:
        argparse.ArgumentParser.parse_args = original
        sys.argv = argv
        signal.signal(signal.SIGTERM, sigterm)
    raise AssertionError(f"`python -m {module}` ran without parsing any arguments")


def test_readme_lists_the_commands_this_test_knows():
    kinds = {" ".join(c[:3]) if c[0] == "python" else c[0] for c in COMMANDS}
    assert {"pip", "python -m experiments.run", "python -m pytest"} <= kinds, kinds
    stages = {c[3] for c in COMMANDS if c[:3] == ["python", "-m", "experiments.run"]}
    assert {"all", "data", "fit", "demo", "export", "motion", "bench"} <= stages, stages


@pytest.mark.parametrize("command", COMMANDS, ids=[" ".join(c)[:60] for c in COMMANDS])
def test_every_readme_command_parses(command):
    if command[0] == "pip":
        extras = pyproject()["project"]["optional-dependencies"]
        for target in (t for t in command[2:] if t.startswith(".")):
            for extra in re.findall(r"\[([^\]]*)\]", target):
                assert set(extra.split(",")) <= set(extras), f"pip extra [{extra}] not in pyproject.toml"
        return
    assert command[:2] == ["python", "-m"], f"a README command this test does not know how to check: {command}"
    if command[2] == "pytest":
        return  # the test command itself: this suite
    parse_only(command[2], command[3:])


def test_options_named_in_the_readme_exist():
    """Options the README names on their own (`--bench 600`, `--gltf-normals off`) belong to some stage."""
    from experiments.run import build_parser

    known = set()
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for parser in sub.choices.values():
        for action in parser._actions:
            known.update(action.option_strings)
    named = {m.split("=")[0] for m in re.findall(r"`(--[a-z][\w-]*=?)", README)}
    assert named and named <= known, f"options in README.md that no stage has: {sorted(named - known)}"


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_shipped_clips_are_package_data():
    """A wheel carries the clips and their README (pyproject's package data globs match them)."""
    globs = pyproject()["tool"]["setuptools"]["package-data"]["jsoft.motion"]
    folder = ROOT / "jsoft" / "motion"
    shipped = {p for g in globs for p in folder.glob(g)}
    assert len([p for p in shipped if p.name.endswith(".bvh.gz")]) == 28
    assert folder / "clips" / "README.md" in shipped


# ---------------------------------------------------------------------------------------------
# running them in a copy of the repository


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """The files a clone has (tracked, plus new files not ignored), copied into an empty folder."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                                capture_output=True, check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: nothing to copy")
    dest = tmp_path_factory.mktemp("clone") / "jsoft"
    for name in filter(None, listed):
        src = ROOT / name
        if src.is_file() and not src.is_symlink():  # files deleted in the work tree are not in a clone
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    assert not (dest.parent / "shared").exists()
    return dest


def run_in(clone: Path, command: list[str], timeout: float) -> str:
    """A README command run as a program in the copy, with no clip folder set in the environment."""
    env = {k: v for k, v in os.environ.items() if k not in ("JSOFT_MOCAP", "JSOFT_SHARED")}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(clone))
    assert command[0] == "python"
    proc = subprocess.run([sys.executable] + command[1:], cwd=clone, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(command)}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


def test_motion_preview_of_a_shipped_clip(clone):
    out = run_in(clone, ["python", "-c", "import jsoft; print(jsoft.__file__)"], 120)
    assert Path(out.strip()).is_relative_to(clone), f"imports jsoft from {out.strip()}, not from the copy"
    command = readme_command("python", "-m", "experiments.run", "motion")
    assert "--render" in command
    run_in(clone, command + ["--frames", "2", "--size", "48", "--gif-fps", "4"], 300)
    folder = clone / "runs" / "motion" / "09_10"
    assert {"motion.npz", "summary.json", "strip.png", "clip.gif"} <= {p.name for p in folder.iterdir()}


@pytest.fixture(scope="module")
def tiny_run(clone) -> Path:
    """runs/default in the copy: an untrained model of the default body (real init functions)."""
    from test_export import write_run

    return write_run(clone / "runs" / "default", "default", body_file=False)


def test_export_of_a_shipped_clip(clone, tiny_run):
    command = readme_command("python", "-m", "experiments.run", "export")
    frames = command.index("--frames")
    run_in(clone, command[:frames + 1] + ["12"] + command[frames + 2:], 300)
    out = clone / "exports" / "02_01"
    assert {"02_01.glb", "02_01.pc2", "02_01_rest.obj", "export.json"} <= {p.name for p in out.iterdir()}
    assert len(list((out / "02_01_ply").glob("*.ply"))) == 12


def test_demo_finds_the_shipped_clips(clone, tiny_run):
    command = readme_command("python", "-m", "experiments.run", "demo")
    port = command.index("--port")
    args = [a for i, a in enumerate(command) if i not in (port, port + 1)]
    args = args[:args.index("--clips")]  # default clips: the shipped ones
    out = run_in(clone, args + ["--bench", "5", "--clip", "09_10"], 300)
    assert '"clip": "09_10"' in out


@pytest.mark.slow
def test_quick_start_on_the_quick_config(clone):
    """The quick start's `all`, on quick.yaml (minutes; default.yaml takes half an hour)."""
    command = readme_command("python", "-m", "experiments.run", "all")
    config = command.index("--config")
    command = command[:config + 1] + ["experiments/configs/quick.yaml"] + command[config + 2:]
    run_in(clone, command, 1800)
    assert (clone / "runs" / "quick" / "report.md").is_file()
