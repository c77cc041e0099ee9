"""Tests of ``rads ahv show`` and ``rads ahv fit`` (DESIGN.md section 3)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rads_core.config import ValveConfig, loads
from rads_core.valve import ValveModel
from server.cli import main

TABLE1 = ValveModel.from_config(ValveConfig())


def _write_csv(path: Path, t: np.ndarray, xy_mm: np.ndarray, header: str = "t_s,x_mm,y_mm") -> Path:
    np.savetxt(path, np.c_[t, xy_mm], delimiter=",", header=header, comments="", fmt="%.9g")
    return path


def test_show_prints_design_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ahv", "show"]) == 0
    out = capsys.readouterr().out
    assert "heart rate: 42.2 BPM" in out
    assert "x range: -3.69 .. 3.10 mm" in out
    assert "y range: -5.94 .. 6.31 mm" in out
    assert "peak speed: x 21.0 mm/s, y 42.1 mm/s" in out
    assert "peak acceleration: x 124 mm/s^2, y 262 mm/s^2" in out
    assert re.search(r"^x\s+0\.0547\s+-1\.7850\s+-2\.4530\s+-0\.5737\s+-0\.7064\s+4\.4050$", out, re.M)
    assert re.search(r"^y\s+0\.3157\s+-3\.7290\s+-2\.7090\s+-2\.4190\s+0\.4965\s+4\.4240$", out, re.M)


def test_show_uses_config_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[valve]\nomega_x = 6.2831853071795862\nomega_y = 6.2831853071795862\n")
    assert main(["ahv", "show", "--config", str(cfg)]) == 0
    assert "heart rate: 60.0 BPM" in capsys.readouterr().out


def test_fit_writes_loadable_snippet(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(7)
    t = np.arange(375) / 25.0 + 2.0
    xy_mm = TABLE1.position(t) * 1e3 + rng.normal(size=(t.size, 2)) * 0.3
    csv = _write_csv(tmp_path / "ahv.csv", t, xy_mm)
    out_path = tmp_path / "valve.toml"
    assert main(["ahv", "fit", str(csv), "--out", str(out_path)]) == 0
    out = capsys.readouterr().out
    m = re.search(r"R\^2: x (\d\.\d+), y (\d\.\d+)", out)
    assert m is not None and float(m.group(1)) > 0.95 and float(m.group(2)) > 0.98
    assert re.search(r"heart rate: 42\.[12] BPM", out)
    assert re.search(r"^x\s+(-?\d+\.\d{4}\s+){5}4\.41\d\d$", out, re.M)
    cfg = loads(out_path.read_text())  # the snippet is a valid --config file
    fitted = ValveModel.from_config(cfg.valve)
    assert fitted.omega == pytest.approx(TABLE1.omega, rel=0.005)
    np.testing.assert_allclose(fitted.coefficients, TABLE1.coefficients, atol=0.1e-3)
    # the fitted model reproduces the samples with the printed residual level
    resid = fitted.position(t) * 1e3 - xy_mm
    assert np.sqrt(np.mean(resid**2)) == pytest.approx(0.3, rel=0.15)


def test_fit_prints_snippet_without_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = np.arange(200) / 25.0
    csv = _write_csv(tmp_path / "a.csv", t, TABLE1.position(t) * 1e3)
    assert main(["ahv", "fit", str(csv)]) == 0
    out = capsys.readouterr().out
    snippet = out[out.index("[valve]"):]
    assert ValveModel.from_config(loads(snippet).valve).omega == pytest.approx(TABLE1.omega, rel=1e-8)


def test_fit_column_order_and_comments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = np.arange(200) / 25.0
    xy = TABLE1.position(t) * 1e3
    path = tmp_path / "b.csv"
    lines = ["# annotated by hand", "y_mm,t_s,x_mm"] + [f"{y},{tt},{x}" for tt, (x, y) in zip(t, xy, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    assert main(["ahv", "fit", str(path)]) == 0
    assert "R^2: x 1.000, y 1.000" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("", "empty file"),
        ("t,x,y\n0,1,2\n", "missing column(s) t_s, x_mm, y_mm"),
        ("t_s,x_mm,y_mm\n0,1,2\n0.04,abc,3\n", "data row 3"),
        ("t_s,x_mm,y_mm\n" + "".join(f"{i / 25},{i % 3},{i % 5}\n" for i in range(6)), "too few samples: 6"),
        ("t_s,x_mm,y_mm\n" + "".join(f"{(i % 7) / 25},{i % 3},{i % 5}\n" for i in range(30)), "strictly increasing"),
        ("t_s,x_mm,y_mm\n" + "".join(f"{i / 25},{'nan' if i == 4 else i % 3},{i % 5}\n" for i in range(30)), "NaN"),
    ],
)
def test_fit_bad_files(tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str, message: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    assert main(["ahv", "fit", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rads: error:") and message in err


def test_fit_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ahv", "fit", str(tmp_path / "nope.csv")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_console_script_ahv_show() -> None:
    """The installed ``rads`` console script runs ``ahv show`` end to end."""
    script = shutil.which("rads") or str(Path(sys.executable).with_name("rads"))
    assert Path(script).exists(), "the `rads` console script is not installed (pip install -e .)"
    proc = subprocess.run([script, "ahv", "show"], capture_output=True, text=True, check=False, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "heart rate: 42.2 BPM" in proc.stdout


def test_fit_real_phantom_csv_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`rads ahv fit` on the real phantom POI x/y (sampling rate ASSUMED 25 Hz)."""
    src = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "heart-surface-motion" / "measuresPhantom.csv"
    if not src.is_file():
        pytest.fail(f"real heart-surface data missing: expected {src} (shared/ must sit beside the repository)")
    data = np.genfromtxt(src, delimiter=",", names=True)
    t = np.arange(data.size) / 25.0
    csv = _write_csv(tmp_path / "phantom.csv", t, np.c_[data["poi_x"], data["poi_y"]])
    assert main(["ahv", "fit", str(csv), "--out", str(tmp_path / "v.toml")]) == 0
    out = capsys.readouterr().out
    period = float(re.search(r"period (\d+\.\d+) s", out).group(1))  # type: ignore[union-attr]
    assert period * 25.0 == pytest.approx(16.78, rel=0.01)
    assert ValveModel.from_config(loads((tmp_path / "v.toml").read_text()).valve).period * 25 == pytest.approx(16.78, rel=0.01)
