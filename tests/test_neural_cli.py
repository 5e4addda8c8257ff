"""Without torch, the neural commands say which extra to install (``sslang[neural]``), not a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

# A fresh interpreter in which `import torch` fails, as on an install without the neural extra.
NO_TORCH = """
import sys
sys.modules["torch"] = None
from click.testing import CliRunner
from sslang.cli.main import main
r = CliRunner().invoke(main, sys.argv[1:])
print(r.output)
sys.exit(r.exit_code)
"""


@pytest.mark.parametrize("command", ["train", "model"])
def test_a_neural_command_without_torch_names_the_neural_extra(command):
    r = subprocess.run([sys.executable, "-c", NO_TORCH, command, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"'sslang {command}' needs torch: pip install 'sslang[neural]'" in r.stdout
    assert "Traceback" not in r.stdout + r.stderr
