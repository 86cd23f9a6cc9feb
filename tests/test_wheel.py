"""The installed wheel: the package and its shipped cards come from the install, and the
default card there is the repository's ``models/default.toml``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from diffastro_bayes import cards

ROOT = Path(__file__).resolve().parent.parent

pytest.importorskip("hatchling", reason="building the wheel needs hatchling (the 'test' extra)")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The package built as a wheel from this checkout and installed into a fresh folder."""
    base = tmp_path_factory.mktemp("wheel")
    dist, target = base / "dist", base / "site"
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(dist), str(ROOT)], check=True, capture_output=True, env=env, cwd=base)
    (wheel,) = dist.glob("diffastro_bayes-*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, env=env, cwd=base)
    return base, target


def _run_installed(base: Path, target: Path, code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(target)
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=base, capture_output=True, text=True)


def test_installed_wheel_ships_the_default_card(installed):
    base, target = installed
    code = ("import json, diffastro_bayes; from diffastro_bayes import cards; "
            "print(json.dumps({'file': diffastro_bayes.__file__, 'dir': str(cards.builtin_cards_dir()), "
            "'card': cards.load_card(None), 'names': sorted(p.stem for p in cards.builtin_cards_dir().glob('*.toml'))}))")
    out = _run_installed(base, target, code)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(got["file"]).resolve().is_relative_to(target.resolve())
    assert Path(got["dir"]).resolve().is_relative_to(target.resolve())
    assert got["card"] == cards.load_card(ROOT / "models" / "default.toml")
    assert got["card"]["priors"]["pm"]["scale"] == 1000.0
    assert got["names"] == sorted(p.stem for p in (ROOT / "models").glob("*.toml"))


def test_installed_wheel_without_cards_refuses(installed, tmp_path):
    """Shipped cards removed from (a copy of) the install: a clear error, no fallback to the schema."""
    base, target = installed
    target = Path(shutil.copytree(target, tmp_path / "site"))
    code = ("import shutil, diffastro_bayes, pathlib; "
            "shutil.rmtree(pathlib.Path(diffastro_bayes.__file__).parent / 'cards'); "
            "from diffastro_bayes import cards, errors\n"
            "try:\n    cards.load_card(None)\nexcept errors.CardError as e:\n    print('refused:', e)\n")
    out = _run_installed(base, target, code)
    assert out.returncode == 0, out.stderr
    assert "refused: the shipped model cards are missing" in out.stdout
