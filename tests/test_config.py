"""The configuration schema: one table behind the defaults, the validator, the TOML writer
and the README's configuration table."""
import copy
import re
import tomllib
from pathlib import Path

import pytest

from ftsmc_jax import controllers
from ftsmc_jax.config import ConfigError, resolve_config, to_toml, validate
from ftsmc_jax._machine import memory_bytes
from ftsmc_jax.many_runs import SIGNALS
from ftsmc_jax.schema import SAMPLED_SIGNALS, SECTIONS, readme_table

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_table_is_the_schema():
    text = README.read_text()
    match = re.search(r"<!-- configuration table:[^\n]*-->\n(.*?)\n<!-- end of the configuration "
                      r"table -->", text, re.S)
    assert match, "README.md has lost its configuration table markers"
    assert match.group(1) == readme_table(), ("README.md's configuration table differs from "
                                              "ftsmc_jax/schema.py: paste `ftsmc config "
                                              "--table` into it")


def test_every_key_of_the_schema_is_in_the_table_and_the_file():
    table = readme_table()
    cfg = resolve_config()
    written = tomllib.loads(to_toml(cfg))
    assert written == cfg
    for name, section in SECTIONS.items():
        assert f"`[{name}]`" in table
        for key in section.keys:
            assert f"`{key.name}`" in table
            assert key.name in written[name]


def test_every_controller_is_a_choice_and_brings_its_sections():
    assert SECTIONS["controller"].key("kind").choices == controllers.names()
    for name in controllers.names():
        for section in controllers.lookup(name).sections:
            assert SECTIONS[section.name] is section
        cfg = resolve_config(values={"controller.kind": name})
        assert cfg["controller"]["kind"] == name


def test_validation_changes_nothing_and_resolving_copies():
    base = {"controller": {"k1": 30}}
    base_copy = copy.deepcopy(base)
    cfg = resolve_config(base=base)
    assert base == base_copy                       # the caller's dict is untouched
    assert cfg["controller"]["k1"] == [30.0, 30.0]  # a scalar applies to every joint
    frozen = copy.deepcopy(cfg)
    validate(cfg)
    assert cfg == frozen


def test_typed_values_apply_last_and_are_checked():
    cfg = resolve_config(overrides=["simulation.t_final=3.0"], values={"simulation.t_final": 0.5})
    assert cfg["simulation"]["t_final"] == 0.5
    with pytest.raises(ConfigError, match="controller.torque_limit"):
        resolve_config(values={"controller.torque_limit": -1.0})


def test_a_study_default_is_derived_under_the_file_and_the_overrides(tmp_path):
    """A Monte Carlo study's tolerance is its own per precision, atol follows it, and a
    file's or an override's rtol wins over it; a single run keeps the general default."""
    from ftsmc_jax.montecarlo import MonteCarloSpec
    from ftsmc_jax.schema import DEFAULT_RTOL, MONTECARLO_RTOL

    def study(**kw):
        return MonteCarloSpec(n=1, **kw).resolve()["simulation"]

    assert MONTECARLO_RTOL["float64"] != DEFAULT_RTOL["float64"]
    assert resolve_config()["simulation"]["rtol"] == DEFAULT_RTOL["float64"]
    sim = study()
    assert sim["rtol"] == MONTECARLO_RTOL["float64"]
    # the decimal that rtol / 100 reads as (1e-9 / 100 is 1.0000000000000001e-11)
    assert sim["atol"] == pytest.approx(MONTECARLO_RTOL["float64"] / 100, rel=1e-15)
    assert study(overrides=("simulation.precision='float32'",))["rtol"] == \
        MONTECARLO_RTOL["float32"]
    sim = study(overrides=("simulation.rtol=1e-11",))
    assert (sim["rtol"], sim["atol"]) == (1e-11, 1e-13)
    path = tmp_path / "tolerance.toml"
    path.write_text("[simulation]\nrtol = 1e-7\n")
    assert study(config=str(path))["rtol"] == 1e-7


def test_a_trajectory_that_cannot_fit_in_memory_is_refused_before_any_work():
    # 1e9 s sampled every 1 ms: 1e12 samples of 10 signals x 2 joints, far beyond any memory
    with pytest.raises(ConfigError) as info:
        resolve_config(overrides=["simulation.t_final=1e9"])
    message = str(info.value)
    assert message.startswith("simulation.t_final:") and "\n" not in message
    assert "TiB" in message or "PiB" in message
    # the largest horizon that fits passes (and its size is what the check says: every
    # signal a saved trajectory holds, three copies)
    fits = memory_bytes() / (len(SIGNALS) * 2 * 8 * 3) * 1e-3 * 0.9
    resolve_config(overrides=[f"simulation.t_final={round(fits)}.0",
                              "simulation.dt=0.001", "simulation.dt_first=0.001"])
    # the memory check counts every signal a saved trajectory holds
    assert SAMPLED_SIGNALS == len(SIGNALS)
