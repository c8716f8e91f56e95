"""The CI entry point is a shell script that nothing else executes before CI
does: a syntax error in it (a mangled comment once cost a whole CI run, exit 2
after 0 s) is caught here, and so is losing the README's test command."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CI = ROOT / ".ci" / "run"


@pytest.mark.skipif(shutil.which("bash") is None, reason="bash is not installed")
def test_ci_entry_parses_as_bash():
    done = subprocess.run(["bash", "-n", str(CI)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def _commands(script: str) -> list[str]:
    lines = (line.split("#", 1)[0].strip() for line in script.splitlines())
    return [line for line in lines if line]


def test_ci_entry_runs_the_readme_test_command_and_the_validation():
    commands = _commands(CI.read_text())
    readme = (ROOT / "README.md").read_text()
    fenced = re.findall(r"```(?:sh|bash|console)?\n(.*?)```", readme, flags=re.S)
    readme_commands = {c for block in fenced for c in _commands(block)}
    assert "make test" in readme_commands, "the README no longer shows `make test`"
    assert "make test" in commands
    assert "make validate" in commands
    assert commands.index("make test") < commands.index("make validate")
    assert commands[0].startswith("set -euo pipefail")
