"""Config: presets, TOML round trip, --set parsing, and each kind of bad value refused by name."""

import tomllib
from pathlib import Path

import pytest

from apclab.config import Config, ConfigError, from_dict, load_toml, markdown_table, parse_set, preset, to_toml


def test_paper_preset_is_the_papers_values():
    cfg = preset("paper")
    assert cfg == Config()
    assert (cfg.model.d, cfg.model.hyper_hidden, cfg.model.hyper_layers) == (32, 256, 4)
    assert (cfg.inference.eta, cfg.inference.steps_per_transition, cfg.train.lr) == (0.1, 1, 1e-3)


def test_toml_round_trip(tmp_path):
    for name in ("paper", "small", "debug"):
        path = tmp_path / f"{name}.toml"
        path.write_text(to_toml(preset(name)))
        assert load_toml(path) == preset(name)


def test_set_overrides_with_types():
    cfg = parse_set(["model.variant=rnn", "inference.eta=0.05", "train.batch_size=7", "train.tensorboard=true",
                     "train.lr=1"], preset("paper"))
    assert (cfg.model.variant, cfg.inference.eta, cfg.train.batch_size, cfg.train.tensorboard) == ("rnn", 0.05, 7, True)
    assert cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)


@pytest.mark.parametrize("item,message", [
    ("train.lr=-1", "train.lr: must be > 0, got -1.0"),
    ("train.lr=0", "train.lr: must be > 0, got 0.0"),
    ("model.d=0", "model.d: must be > 0, got 0"),
    ("model.d=abc", "model.d: expected int, got str 'abc'"),
    ("model.d=1.5", "model.d: expected int, got float 1.5"),
    ("model.variant=lstm", "model.variant: must be one of basis, rnn, got 'lstm'"),
    ("vision.context_input=depth", "vision.context_input: must be one of rgb, rgbd, got 'depth'"),
    ("train.bogus=1", "unknown key train.bogus"),
    ("nosection.d=1", "unknown section [nosection]"),
    ("inference.lam=-0.1", "inference.lam: must be >= 0"),
    ("vision.decoder_width=-8", "vision.decoder_width: must be >= 0, got -8"),
    ("inference.adam_beta1=1.0", "inference.adam_beta1: must be in [0, 1)"),
    ("model.d", "expected section.key=value"),
])
def test_bad_values_refused_by_name(item, message):
    with pytest.raises(ConfigError, match=None) as err:
        parse_set([item], preset("paper"))
    assert message in str(err.value)


def test_bad_toml_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nlr = 1")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_toml(bad)
    bad.write_text("[train]\nlr = 'fast'\n")
    with pytest.raises(ConfigError, match=r"bad.toml: train.lr: expected float"):
        load_toml(bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_toml(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match=r"\[model\] must be a table"):
        from_dict({"model": 3})


def test_unknown_preset():
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        preset("huge")


def test_docs_config_page_is_in_sync():
    page = Path(__file__).parents[1] / "docs" / "config.md"
    assert page.read_text() == markdown_table(), "regenerate: python -c 'from apclab.config import markdown_table...'"


def test_keys_a_model_never_reads_are_refused_and_left_out_of_its_config_toml():
    from apclab.config import NOT_READ_BY, check_applies, given_keys

    check_applies(["model.n_basis", "train.batch_size"], "episodes")  # the gridworld model reads both
    with pytest.raises(ConfigError, match=r"^f.toml: vision.width does not apply to the gridworld model"):
        check_applies(given_keys({"model": {"d": 4}, "vision": {"width": 4}}), "episodes", "f.toml")
    with pytest.raises(ConfigError, match=r"^--set: train.episodes does not apply to the image model"):
        check_applies(["vision.epochs", "train.episodes"], "frames", "--set")
    text = to_toml(preset("small"), "frames")
    assert "n_basis" not in text and "[vision]" in text
    reread = from_dict(tomllib.loads(text), preset("paper"))
    for key in NOT_READ_BY["frames"]:
        section, name = key.split(".")
        assert getattr(getattr(reread, section), name) == getattr(getattr(preset("paper"), section), name)
    small = preset("small")  # every key the image model reads comes back
    assert reread.vision == small.vision and reread.inference.eta == small.inference.eta and reread.eval == small.eval
    assert "[vision]" not in to_toml(preset("small"), "episodes")
