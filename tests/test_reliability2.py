"""Findings of the second hostile review, each reproduced and now handled."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

import relaxmpc as rm
from relaxmpc.studies.sweep import config_from_dict, load_config


def _planted_module(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / "ran"
    code = tmp_path / "planted.py"
    code.write_text(f"open({str(marker)!r}, 'w').write('x')\n")
    return code, marker


def test_a_sweep_config_runs_no_code(tmp_path):
    code, marker = _planted_module(tmp_path)
    config = tmp_path / "c.toml"
    config.write_text(f'plugins = [{str(code)!r}]\nduration = 0.3\n[grid]\nv_lim = [5.0]\n')
    with pytest.raises(rm.InvalidInputError, match="plugins"):
        load_config(config)
    with pytest.raises(rm.InvalidInputError, match="plugins"):
        config_from_dict({"plugins": [str(code)], "grid": {"v_lim": [5.0]}})
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "sweep", str(config), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "plugins" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not marker.exists()


def test_plugins_asked_for_on_the_command_line_reach_the_config(tmp_path):
    code, marker = _planted_module(tmp_path)
    config = tmp_path / "c.toml"
    config.write_text("duration = 0.3\n[grid]\nv_lim = [5.0]\n")
    loaded = load_config(config, plugins=[str(code)])
    assert marker.exists() and loaded.describe()["plugins"] == [str(code)]
    assert os.path.exists(marker)
