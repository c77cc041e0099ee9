"""Configuration: validation messages and the TOML round trip."""

from __future__ import annotations

import pytest

from rads_core.config import ConfigError, RadsConfig, dumps, loads, replace
from server.cli import main


def test_round_trip_default() -> None:
    cfg = RadsConfig()
    assert loads(dumps(cfg)) == cfg
    assert loads(dumps(cfg, comments=False)) == cfg


def test_round_trip_changed() -> None:
    cfg = replace(RadsConfig(), geometry={"arc_length": 0.0234}, mpc={"parametrisation": "arc"})
    assert loads(dumps(cfg)) == cfg


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("[geometry]\narc_lenght = 0.02\n", "geometry.arc_lenght"),
        ("[nonsense]\nx = 1\n", "[nonsense]"),
        ("[geometry]\narc_length = 'long'\n", "geometry.arc_length"),
        ("[geometry]\narc_length = nan\n", "not finite"),
        ("[geometry]\narc_length = 5.0\n", "0.001..0.2"),
        ("[mpc]\nhorizon = 1.5\n", "mpc.horizon: expected an integer"),
        ("[mpc]\nparametrisation = 'polar'\n", "curvature, arc"),
        ("[mpc]\ncontrol_horizon = 20\n", "mpc.control_horizon"),
        ("[valve]\nx_coefficients = [1e-3]\n", "expected 5 numbers"),
        ("[hysteresis]\nenabled = 1\n", "true or false"),
        ("geometry = 3\n", "must be a table"),
        ("[geometry\n", "invalid TOML"),
    ],
)
def test_rejects_with_named_key(text: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        loads(text)
    assert fragment in str(info.value)


def test_cli_config_show_round_trips(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[loop]\nperiod = 0.02\n")
    assert main(["config", "show", "--config", str(path)]) == 0
    out = capsys.readouterr().out
    assert loads(out).loop.period == 0.02


def test_cli_config_bad_file(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[loop]\nperiod = -1\n")
    assert main(["config", "show", "--config", str(path)]) == 2
    assert "loop.period" in capsys.readouterr().err
