"""Configuration files that set too little: never a silent Case 1.

A TOML file is the preset its `[scenario] name` names with the fields it sets changed, or a
complete configuration; a file that names no preset and is not complete (empty, only
`cegt_version`, only a description, a misspelt name) is one line, exit code 2, nothing written.
"""

from __future__ import annotations

import dataclasses

import pytest

import cegt
from cegt.cli import main
from cegt.config import dumps_toml

REFUSED = {
    "empty": ("", "names no preset"),
    "blank-lines-and-comments": ("\n# nothing here\n\n", "names no preset"),
    "only-cegt-version": ('cegt_version = "0.1.0"\n', "names no preset"),
    "only-an-empty-scenario-table": ("[scenario]\n", "names no preset"),
    "only-a-description": ('[scenario]\ndescription = "my run"\n', "names no preset"),
    "fields-without-a-name": ("[dynamics]\ndt = 0.05\n", "names no preset"),
    "a-name-that-is-not-a-preset": ('[scenario]\nname = "case22"\n', "'case22' is not a preset"),
    "a-misspelt-name-with-fields": ('[scenario]\nname = "Case2"\n[road]\nn_lanes = 2\n',
                                    "'Case2' is not a preset"),
    "a-name-that-is-not-a-string": ("[scenario]\nname = 2\n", "scenario.name"),
    "scenario-not-a-table": ('scenario = "case2"\n', "[scenario]"),
    "a-bad-field-and-no-name": ("[dynamics]\ndt = -1\n", "dynamics.dt"),
}


def run_cli(tmp_path, text: str, capsys) -> tuple[int, str]:
    path = tmp_path / "c.toml"
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "out"
    code = main(["simulate", "--quiet", "--scenario", str(path), "--runs", "1", "--duration", "1",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code != 0 or out.is_dir()
    return code, err


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_a_file_that_sets_too_little_is_refused(tmp_path, capsys, case):
    text, names = REFUSED[case]
    code, err = run_cli(tmp_path, text, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    with pytest.raises(cegt.ConfigError, match=names.replace("[", r"\[")):
        cegt.resolve_config(str(tmp_path / "c.toml"))


def test_a_preset_named_with_fields_changed(tmp_path, capsys):
    code, _ = run_cli(tmp_path, '[scenario]\nname = "case2"\n[dynamics]\ndt = 0.05\n', capsys)
    assert code == 0
    config = cegt.load_results(tmp_path / "out").config
    case2 = cegt.preset("case2")
    assert config.dynamics.dt == 0.05 and config.road == case2.road
    assert config.vehicles == case2.vehicles


def test_a_preset_named_alone_is_that_preset(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[scenario]\nname = "case2-literal"\n')
    assert cegt.resolve_config(str(path)) == cegt.resolve_config("case2-literal")


def test_a_complete_file_may_carry_any_name(tmp_path):
    config = cegt.preset("case2")
    renamed = dataclasses.replace(config, scenario=dataclasses.replace(config.scenario,
                                                                       name="my-study"))
    path = tmp_path / "c.toml"
    path.write_text(dumps_toml(renamed, version="0"), encoding="utf-8")
    back = cegt.resolve_config(str(path))
    assert back == renamed and back.road.n_lanes == 2


def test_a_complete_file_missing_one_field_names_it(tmp_path):
    config = dataclasses.replace(cegt.preset("case1"),
                                 scenario=dataclasses.replace(cegt.preset("case1").scenario,
                                                              name="mine"))
    text = dumps_toml(config).replace("collision_count = \"events\"\n", "")
    path = tmp_path / "c.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(cegt.ConfigError, match="'mine' is not a preset.*metrics.collision_count"):
        cegt.resolve_config(str(path))


def test_a_results_folder_reproduces_itself(tmp_path):
    first = cegt.simulate("case1-literal", runs=2, duration=1.0, out=tmp_path / "a")
    again = cegt.simulate(str(tmp_path / "a"), out=tmp_path / "b")
    assert again.config == first.config
    assert (again.runs.total_reward == first.runs.total_reward).all()
