"""Package-level facts: float64 on import, version, shipped cards."""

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
