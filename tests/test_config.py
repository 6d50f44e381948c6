"""Typed tracker configs: defaults, shipped files, strict loading."""
from __future__ import annotations

import dataclasses
import inspect
import re
import typing

import numpy as np
import pytest

from carttrack.config import (CONFIG_CLASSES, PFConfig, SmootherConfig, UKFConfig, config_hash, default_config_path,
                              load_config)
from carttrack.errors import ConfigError


@pytest.mark.parametrize("name", ["pf", "smoother", "fixedlag", "ukf"])
def test_shipped_file_equals_dataclass_defaults(name):
    path = default_config_path(name)
    assert path.is_file(), path
    assert load_config(name, path) == CONFIG_CLASSES[name](), f"{path} differs from the dataclass defaults"


@pytest.mark.parametrize("name", ["pf", "smoother", "ukf"])
def test_every_key_of_the_shipped_file_is_commented(name):
    lines = default_config_path(name).read_text().splitlines()
    cfg = CONFIG_CLASSES[name]()
    keys = [(sec.name, f.name) for sec in dataclasses.fields(cfg) for f in dataclasses.fields(getattr(cfg, sec.name))]
    for sec, key in keys:
        hits = [ln for ln in lines if ln.split("=")[0].strip() == key]
        assert hits, f"[{sec}] {key} missing from {name}.toml"
    for ln in lines:
        if "=" in ln and not ln.lstrip().startswith("#"):
            assert "#" in ln, f"{name}.toml: key without a comment: {ln!r}"


def _comments(lines, key_re: str, section_re: str | None = None) -> dict:
    """The comment of every key line (``key_re``: groups key, comment) with its continuation
    lines (``   # more``); with ``section_re`` the keys are (section, key)."""
    out, sec, last = {}, None, None
    for ln in lines:
        m = re.match(section_re, ln) if section_re else None
        if m:
            sec, last = m.group(1), None
            continue
        m = re.match(key_re, ln)
        if m:
            last = (sec, m.group(1)) if section_re else m.group(1)
            out[last] = m.group(2).strip()
            continue
        m = re.match(r"^\s+#\s?(.*)$", ln)
        if m and last:
            out[last] += " " + m.group(1).strip()
            continue
        last = None
    return out


def _field_comments(cls) -> dict[str, str]:
    """The comment of every field in config.py (``name: type = default  # comment`` and its
    continuation lines): the one source of the key documentation."""
    return _comments(inspect.getsource(cls).splitlines(), r"^\s+(\w+): [^=]+=.*?#\s?(.*)$")


def _toml_comments(path) -> dict[tuple[str, str], str]:
    return _comments(path.read_text().splitlines(), r"^(\w+)\s*=.*?#\s?(.*)$", r"^\[(\w+)\]")


@pytest.mark.parametrize("name", ["pf", "smoother", "ukf", "verify"])
def test_shipped_file_documents_every_key_as_config_py_does(name):
    """config.py's field comments are the one source: every shipped TOML carries the same
    comment for every key of every section (edit config.py, then the TOML lines named here)."""
    cls = CONFIG_CLASSES[name]
    hints = typing.get_type_hints(cls)
    shipped = _toml_comments(default_config_path(name))
    expected = {(sec.name, key): doc for sec in dataclasses.fields(cls)
                for key, doc in _field_comments(hints[sec.name]).items()}
    every_key = {(s.name, f.name) for s in dataclasses.fields(cls) for f in dataclasses.fields(hints[s.name])}
    assert set(expected) == every_key, f"keys without a comment in config.py: {every_key - set(expected)}"
    for key, doc in expected.items():
        assert shipped.get(key) == doc, f"{name}.toml [{key[0]}] {key[1]}: comment differs from config.py"
    assert set(shipped) == set(expected)


def test_defaults_without_a_file():
    assert load_config("pf") == PFConfig()
    assert load_config("smoother") == SmootherConfig()
    assert load_config("fixedlag") == SmootherConfig()
    assert load_config("ukf") == UKFConfig()


def test_partial_file_overrides_only_its_keys(tmp_path):
    p = tmp_path / "pf.toml"
    p.write_text("[pf]\nparticles = 321\n[motion]\nspeed_max_mps = 2\n")
    cfg = load_config("pf", p)
    assert cfg.pf.particles == 321
    assert cfg.motion.speed_max_mps == 2.0 and isinstance(cfg.motion.speed_max_mps, float)
    assert cfg.measurement == PFConfig().measurement
    assert config_hash(cfg) != config_hash(PFConfig())


def test_hash_is_stable_and_content_based(tmp_path):
    p = tmp_path / "same.toml"
    p.write_text("[pf]\nparticles = %d\n" % PFConfig().pf.particles)
    assert config_hash(load_config("pf", p)) == config_hash(PFConfig())


def test_unknown_key_names_file_and_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[pf]\nparticels = 500\n")
    with pytest.raises(ConfigError) as e:
        load_config("pf", p)
    assert "bad.toml" in str(e.value) and "pf.particels" in str(e.value)


def test_unknown_section_rejected(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[ukf]\nalpha = 1.0\n")
    with pytest.raises(ConfigError, match="ukf"):
        load_config("pf", p)  # the pf config has no [ukf] section


def test_unknown_top_level_key_rejected(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("seed = 3\n")
    with pytest.raises(ConfigError, match="seed"):
        load_config("smoother", p)


@pytest.mark.parametrize("text, key", [
    ("[pf]\nparticles = 'many'\n", "pf.particles"),
    ("[pf]\nparticles = 500.5\n", "pf.particles"),
    ("[pf]\nparticles = true\n", "pf.particles"),
    ("[map]\nenabled = 1\n", "map.enabled"),
    ("[motion]\nspeed_max_mps = 'fast'\n", "motion.speed_max_mps"),
    ("motion = 3\n", "motion"),
])
def test_wrong_types_rejected(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config("pf", p)
    assert key in str(e.value) and "bad.toml" in str(e.value)


@pytest.mark.parametrize("text", [
    "[pf]\nparticles = 1\n",
    "[map]\nfloor = 0\n",
    "[measurement]\ntemperature = -1\n",
    "[smoother]\nrobust = 'bisquare'\n",
])
def test_bad_values_rejected(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError):
        load_config("smoother", p)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("pf", tmp_path / "nope.toml")
    p = tmp_path / "broken.toml"
    p.write_text("[pf\nparticles = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config("pf", p)


def test_unknown_tracker_config():
    with pytest.raises(ConfigError):
        load_config("kalman")


def test_config_path_reaches_the_tracker(tmp_path):
    from carttrack.trackers import StoreContext, make_tracker
    p = tmp_path / "pf.toml"
    p.write_text("[pf]\nparticles = 123\n")
    ctx = StoreContext(np.zeros((0, 2)), np.zeros(0), [], p, 0)
    tr = make_tracker("pf", ctx)
    assert tr.cfg.pf.particles == 123
    bad = tmp_path / "bad.toml"
    bad.write_text("[pf]\nnope = 1\n")
    with pytest.raises(ConfigError):
        make_tracker("pf", StoreContext(np.zeros((0, 2)), np.zeros(0), [], bad, 0))


@pytest.mark.parametrize("name", ["pf", "smoother", "ukf", "verify"])
def test_every_declared_rule_is_enforced_at_its_edge(tmp_path, name):
    """Each key with a rule on its field (between / positive / non_negative / at_least):
    its default obeys it, the value just outside is refused naming the key."""
    import math
    from carttrack.config import _check_rule, rule_text
    cls = CONFIG_CLASSES[name]
    hints = typing.get_type_hints(cls)
    checked = 0
    for sec in dataclasses.fields(cls):
        for f in dataclasses.fields(hints[sec.name]):
            rule = f.metadata.get("rule")
            if rule is None:
                continue
            lo, hi, lo_open, hi_open = rule
            _check_rule("<defaults>", f.name, f, getattr(getattr(cls(), sec.name), f.name))  # the default obeys it
            tp = typing.get_type_hints(hints[sec.name])[f.name]
            bad = lo if lo_open else (lo - 1 if tp is int else lo - 1e-3)
            if lo == -math.inf or (tp is int and lo_open):
                bad = hi if hi_open else hi + 1
            p = tmp_path / f"{sec.name}-{f.name}.toml"
            p.write_text(f"[{sec.name}]\n{f.name} = {tp(bad)!r}\n".replace("'", ""))
            with pytest.raises(ConfigError, match=rf"{sec.name}\.{f.name}'? {re.escape(rule_text(rule))}"):
                load_config(name, p)
            checked += 1
    assert checked >= 5
