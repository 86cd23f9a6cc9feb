"""Package-level facts: float64 and the compilation cache on import, version, shipped cards."""

import os
import subprocess
import sys

import pytest

from diffastro_bayes import cards, errors


def test_import_switches_jax_to_float64():
    # a fresh interpreter without JAX_ENABLE_X64: importing the package must turn x64 on
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    code = ("import jax, jax.numpy as jnp; assert not jax.config.jax_enable_x64; "
            "import diffastro_bayes; print(jnp.zeros(1).dtype, jnp.asarray(1.0).dtype)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["float64", "float64"]


def _fresh(code, tmp_path, **env_over):
    """Run ``code`` in a new interpreter with HOME and XDG_CACHE_HOME in ``tmp_path`` (never
    the real cache) and no JAX or diffastro cache settings but ``env_over``; its last line."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE", "JAX_ENABLE_COMPILATION"))
           and k != "DIFFASTRO_JAX_CACHE"}
    env.update({"HOME": str(tmp_path / "home"), "XDG_CACHE_HOME": str(tmp_path / "xdg"), **env_over})
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


_BEFORE = ("import os, sys, diffastro_bayes as d; assert 'jax' not in sys.modules; "
           "print(os.environ.get('JAX_COMPILATION_CACHE_DIR'), os.environ.get('JAX_ENABLE_COMPILATION_CACHE'))")
_COMPILE = ("import diffastro_bayes as d, jax; jax.jit(lambda x: x * 2.0 + 1.0)(3.0).block_until_ready(); "
            "print(jax.config.jax_compilation_cache_dir)")


def test_compilation_cache_folder_and_opt_outs(tmp_path):
    """On by default in $XDG_CACHE_HOME/diffastro_bayes/jax (set through the environment
    before JAX is imported, through jax.config after); DIFFASTRO_JAX_CACHE=0 turns it off,
    a path moves it; a folder set for JAX itself is never overridden."""
    xdg = tmp_path / "xdg" / "diffastro_bayes" / "jax"
    assert _fresh(_BEFORE, tmp_path) == f"{xdg} None"
    assert _fresh(_BEFORE, tmp_path, DIFFASTRO_JAX_CACHE="0") == "None None"
    assert _fresh(_BEFORE, tmp_path, DIFFASTRO_JAX_CACHE=str(tmp_path / "mine")) == f"{tmp_path / 'mine'} None"
    assert _fresh(_BEFORE, tmp_path, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jaxown")) == f"{tmp_path / 'jaxown'} None"
    assert _fresh(_BEFORE, tmp_path, XDG_CACHE_HOME="") == f"{tmp_path / 'home' / '.cache' / 'diffastro_bayes' / 'jax'} None"
    # JAX imported first: jax.config, and a program really lands in the folder
    assert _fresh("import jax; " + _COMPILE, tmp_path) == str(xdg)
    assert any(xdg.iterdir())
    own = tmp_path / "own"
    code = f"import jax; jax.config.update('jax_compilation_cache_dir', {str(own)!r}); " + _COMPILE
    assert _fresh(code, tmp_path) == str(own)


def test_no_jax_cache_flag_turns_the_cache_off(tmp_path):
    """``diffastro --no-jax-cache`` (before or after the command) turns the cache off before
    JAX is imported: nothing is written to the folder."""
    from diffastro_bayes.cli.main import build_parser

    p = build_parser("solve")
    assert not p.parse_args(["solve", "x.nc", "--out", "y.nc"]).no_jax_cache
    assert p.parse_args(["--no-jax-cache", "solve", "x.nc", "--out", "y.nc"]).no_jax_cache
    assert p.parse_args(["solve", "x.nc", "--no-jax-cache", "--out", "y.nc"]).no_jax_cache
    code = ("import diffastro_bayes as d, os, sys; d.configure_jax_cache(False); assert 'jax' not in sys.modules; "
            "import jax; jax.jit(lambda x: x * 2.0 + 1.0)(3.0).block_until_ready(); "
            "print(os.environ.get('JAX_COMPILATION_CACHE_DIR'), jax.config.jax_enable_compilation_cache)")
    assert _fresh(code, tmp_path) == "None False"
    assert not (tmp_path / "xdg" / "diffastro_bayes" / "jax").exists()


@pytest.mark.parametrize("name", sorted(p.stem for p in cards.builtin_cards_dir().glob("*.toml")))
def test_shipped_cards_load(name):
    card = cards.load_card(name)
    assert card["name"] == name
    assert cards.loads(cards.dumps(card)) == card  # the recorded card round-trips


def test_paper_cards_switch_the_three_models():
    perfect, lin, full = (cards.load_card(f"{m}_g14") for m in ("perfect", "linear_pm", "full"))
    assert not perfect["effects"]["proper_motion"] and not perfect["model"]["calibration"]
    assert lin["model"]["proper_motion"] and not lin["model"]["calibration"] and not lin["effects"]["calibration"]
    assert full["model"]["proper_motion"] and full["model"]["calibration"] and full["effects"]["calibration"]
    assert cards.load_card("default")["scenario"]["gmag_max"] == 16.0


def test_card_errors_name_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scan]\nn_transit = 4\n")
    with pytest.raises(errors.CardError, match="unknown card key 'scan.n_transit'"):
        cards.load_card(bad)
    with pytest.raises(errors.CardError, match="'scan.n_transits' must be an integer"):
        cards.load_card(None, ["scan.n_transits=4.5"])
    with pytest.raises(errors.CardError, match="scan.n_transits must be at least 1"):
        cards.load_card(None, ["scan.n_transits=0"])
    with pytest.raises(errors.CardError, match="outside the noise model"):
        cards.load_card(None, ["scenario.gmag_max=17"])
    with pytest.raises(errors.CardError, match="noise_scale must be positive"):
        cards.load_card(None, ["truth.noise_scale=-1"])
    with pytest.raises(errors.CardError, match="no card 'nosuchcard'"):
        cards.load_card("nosuchcard")


def test_set_overrides_parse_toml_values():
    card = cards.load_card("default", ["scan.n_transits=4", "model.likelihood=student_t", "effects.noise=false",
                                       "priors.pm.scale=10"])
    assert card["scan"]["n_transits"] == 4 and card["model"]["likelihood"] == "student_t"
    assert card["effects"]["noise"] is False and card["priors"]["pm"]["scale"] == 10.0
