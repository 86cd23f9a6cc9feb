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


def _fresh(code, tmp_path, stderr=False, **env_over):
    """Run ``code`` in a new interpreter with HOME and XDG_CACHE_HOME in ``tmp_path`` (never
    the real cache) and no JAX or diffastro cache settings but ``env_over``; its last line
    (and its stderr, with ``stderr``)."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE", "JAX_ENABLE_COMPILATION"))
           and k != "DIFFASTRO_JAX_CACHE"}
    env.update({"HOME": str(tmp_path / "home"), "XDG_CACHE_HOME": str(tmp_path / "xdg"), **env_over})
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    last = out.stdout.strip().splitlines()[-1]
    return (last, out.stderr) if stderr else last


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


def test_an_unwritable_cache_folder_is_one_line_and_no_cache(tmp_path):
    """A cache folder that cannot be made (here: below a regular file) turns the cache off
    with one warning line, instead of a JAX warning for every program compiled."""
    (tmp_path / "afile").write_text("not a folder")
    bad = str(tmp_path / "afile" / "cache")
    last, err = _fresh(_BEFORE, tmp_path, stderr=True, DIFFASTRO_JAX_CACHE=bad)
    assert last == "None false"
    assert err.count("cannot be written") == 1 and bad in err
    last, err = _fresh(_COMPILE, tmp_path, stderr=True, DIFFASTRO_JAX_CACHE=bad)
    assert "UserWarning" not in err and err.count("cannot be written") == 1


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


# --- one override mechanism, one value parser ------------------------------------------------------


def test_grid_values_are_toml_values():
    assert cards.parse_grid("model.quadratic=true,false") == ("model.quadratic", [True, False])
    assert cards.parse_grid("priors.pm.scale=10, 47.5,1e2") == ("priors.pm.scale", [10, 47.5, 100.0])
    assert cards.parse_grid("model.likelihood=normal,'student_t'") == ("model.likelihood", ["normal", "student_t"])
    assert cards.parse_grid("instrument.ccd_rows=[1, 2],[2, 3]") == ("instrument.ccd_rows", [[1, 2], [2, 3]])
    assert cards.parse_value("true") is True and cards.parse_value("student_t") == "student_t"
    with pytest.raises(errors.CardError, match="twice"):
        cards.parse_grids(["priors.pm.scale=1", "priors.pm.scale=2"], "--prior")
    with pytest.raises(errors.CardError, match="empty value"):
        cards.parse_grid("priors.pm.scale=1,,2")


@pytest.mark.parametrize("text", ["priors.pm.scale=10,47,100", "priors.cal.family=normal,laplace",
                                  "priors.pm.df=3.5,true", "model.quadratic=true,false"])
def test_prior_and_sweep_options_parse_alike(text):
    """``diffastro sweep --prior`` and ``diffastro sensitivity --sweep`` read the same text the same way."""
    assert cards.parse_grids([text], "--prior") == cards.parse_grids([text], "--sweep") == dict([cards.parse_grid(text)])


def test_override_takes_set_strings_nested_and_dotted_dicts():
    base = cards.default_card()
    a = cards.override(base, ["priors.pm.scale=10", "model.quadratic=true"])
    b = cards.override(base, {"priors": {"pm": {"scale": 10}}, "model": {"quadratic": True}})
    c = cards.override(base, {"priors.pm.scale": 10.0, "model.quadratic": True})
    assert a == b == c and a["priors"]["pm"]["scale"] == 10.0 and a["model"]["quadratic"] is True
    assert base == cards.default_card()  # a copy: the base is untouched
    assert cards.override(base, None) == base and cards.override(base, None) is not base
    with pytest.raises(errors.CardError, match="scan.n_transits must be at least 1"):
        cards.override(base, {"scan.n_transits": 0})  # validated


@pytest.mark.parametrize("how", ["set", "nested", "dotted", "prior", "sweep"])
def test_unknown_key_is_one_card_error_naming_it(how):
    from diffastro_bayes.analysis import sensitivity, sweep

    base = cards.default_card()
    with pytest.raises(errors.CardError) as info:
        if how == "set":
            cards.load_card(None, ["priors.pmx.scale=3"])
        elif how == "nested":
            cards.override(base, {"priors": {"pmx": {"scale": 3.0}}})
        elif how == "dotted":
            cards.override(base, {"priors.pmx.scale": 3.0})
        elif how == "prior":  # refused before any simulation or fit
            sweep.sweep_map(base, None, cards.parse_grids(["priors.pmx.scale=1,2"], "--prior"), progress=False)
        else:  # refused before the baseline fit (no observations are needed to see it)
            sensitivity.prior_sweep(None, base, cards.parse_grids(["priors.pmx.scale=1,2"], "--sweep"))
    msg = str(info.value)
    assert "priors.pmx" in msg and "\n" not in msg


# --- one default card ----------------------------------------------------------------------------


def test_one_default_card():
    card = cards.default_card()
    assert card == cards.load_card(None) == cards.load_card("default")
    assert card == cards.load_card(cards.builtin_cards_dir() / "default.toml")
    assert card["priors"]["pm"]["scale"] == 1000.0  # the shipped card's, not the schema's 47 mas/yr
    assert cards.DEFAULTS["priors"]["pm"]["scale"] == 47.0
    assert "schema" in cards.__doc__


def test_functions_without_a_card_take_the_default_card(monkeypatch):
    from diffastro_bayes import simulate
    from diffastro_bayes.analysis import sweep

    class Taken(Exception):
        pass

    def default_card(*a, **k):
        raise Taken

    monkeypatch.setattr(cards, "default_card", default_card)
    for call in (lambda: simulate.simulate(None), lambda: sweep.sweep_map(None, progress=False)):
        with pytest.raises(Taken):
            call()


def test_missing_shipped_cards_are_an_error(tmp_path, monkeypatch):
    """No silent fallback to the schema when the shipped cards are not installed."""
    fake = tmp_path / "site" / "diffastro_bayes"
    fake.mkdir(parents=True)
    monkeypatch.setattr(cards, "__file__", str(fake / "cards.py"))
    with pytest.raises(errors.CardError, match="shipped model cards are missing"):
        cards.builtin_cards_dir()
    with pytest.raises(errors.CardError, match="shipped model cards are missing"):
        cards.load_card(None)


# --- card paths ---------------------------------------------------------------------------------------


def test_card_argument_is_a_path_or_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cards.resolve_card_path("full_g13") == cards.builtin_cards_dir() / "full_g13.toml"
    mine = tmp_path / "full_g13.toml"
    mine.write_text("name = 'mine'\n[scan]\nn_transits = 2\n")
    assert cards.load_card("full_g13.toml")["name"] == "mine"  # ends in .toml: the file here
    assert cards.load_card("full_g13")["name"] == "full_g13"  # a name: the shipped card
    cases = [
        ("nosuch/full_g13.toml", "no card file 'nosuch/full_g13.toml': it does not exist"),  # no fallback by stem
        ("full_g99.toml", "no card file 'full_g99.toml'"),
        (str(tmp_path / "full_g13"), "card files end in .toml"),  # a path without the suffix
        ("nosuchcard", "no card 'nosuchcard'"),
    ]
    (tmp_path / "plain").write_text("name = 'plain'\n")
    cases.append(("plain", "card files end in .toml"))  # an existing file without the suffix
    (tmp_path / "full_g13").write_text("name = 'x'\n")
    (tmp_path / "folder.toml").mkdir()
    cases.append(("folder.toml", "is not a file"))
    for arg, needle in cases:
        with pytest.raises(errors.CardError, match=None) as info:
            cards.load_card(arg)
        assert needle in str(info.value) and "\n" not in str(info.value), (arg, str(info.value))


def test_non_utf8_card_is_one_card_error(tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("description = 'Ångström'\n".encode("latin-1"))
    with pytest.raises(errors.CardError, match="not UTF-8") as info:
        cards.load_card(bad)
    assert "\n" not in str(info.value) and str(bad) in str(info.value)


def test_cited_documents_exist():
    """Every ``docs/*.md`` the package or the tests cite is in the repository."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    cited = {m for p in [*root.joinpath("diffastro_bayes").rglob("*.py"), *root.joinpath("tests").glob("*.py")]
             for m in re.findall(r"docs/[\w.-]+\.md", p.read_text(encoding="utf-8"))}
    assert "docs/physics.md" in cited
    assert not [c for c in sorted(cited) if not (root / c).is_file()]
    assert not [p for p in root.joinpath("diffastro_bayes").rglob("*.py") if "PHYSICS.md" in p.read_text()]
