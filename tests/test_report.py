"""The paper-figure report from a synthetic experiment directory (sines + noise)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from dashboards.main import run_report
from dashboards.report import ReportError, summary_markdown, write_report

JOINTS = 2
NODES = 5


def write_experiment(root: Path, *, duration_s: float = 36.0, rate_hz: float = 250.0) -> Path:
    """A results.json + traces/*.npz in the runner's format; conventional is noisier (chattering)."""
    rng = np.random.default_rng(7)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    q_d = np.column_stack([np.radians(20) * np.sin(np.pi / 18 * t), np.radians(20) * np.sin(np.pi / 10 * t)])
    (root / "traces").mkdir(parents=True)
    results: dict[str, object] = {"config": {"robot": "mrm2"}, "duration_s": duration_s, "controllers": {}}
    for name, err_amp, chatter in (("rbf_robust", 0.002, 0.005), ("robust", 0.006, 0.05), ("pd", 0.02, 0.0)):
        e = err_amp * np.sin(3 * t)[:, None] + err_amp * 0.3 * rng.standard_normal((t.size, JOINTS))
        q = q_d + e
        tau = np.column_stack([0.12 * np.cos(np.pi / 18 * t), 0.1 * np.cos(np.pi / 10 * t)])
        tau = tau + chatter * np.sign(np.sin(40 * t))[:, None]
        w = np.stack(
            [np.tanh(0.1 * t)[:, None] * (k + 1) * 0.1 * np.ones((1, JOINTS)) for k in range(NODES)], -1
        )
        np.savez(
            root / "traces" / f"{name}.npz",
            t_s=t,
            q_d_rad=q_d,
            q_rad=q,
            e_rad=e,
            tau_cmd_nm=tau,
            tau_est_nm=tau * 101,
            current_cmd_a=tau / 0.321,
            w_z=w,
            w_d=-0.5 * w,
        )
        results["controllers"][name] = {  # type: ignore[index]
            "joints": [
                {
                    "name": f"joint{j + 1}",
                    "tracking_rms_deg": float(np.degrees(np.sqrt(np.mean(e[:, j] ** 2)))),
                    "tracking_max_deg": float(np.degrees(np.abs(e[:, j]).max())),
                    "torque_rms_nm": float(np.sqrt(np.mean(tau[:, j] ** 2))),
                    "chattering_nm": chatter,
                    "weight_max_abs": float(np.abs(w[:, j]).max()),
                }
                for j in range(JOINTS)
            ]
        }
    results["torque_rms_reduction"] = [0.333, 0.4]
    (root / "results.json").write_text(json.dumps(results))
    return root


def _ink_fraction(png: Path) -> float:
    img = mpimg.imread(png)[..., :3]
    return float((img.mean(axis=-1) < 0.9).mean())


def test_report_writes_eight_readable_figures_and_summary(tmp_path: Path) -> None:
    d = write_experiment(tmp_path / "exp", rate_hz=100.0)
    paths = write_report(d)
    pngs = sorted(p.name for p in paths if p.suffix == ".png")
    assert pngs == [
        "fig2_joint1_tracking.png",
        "fig3_joint2_tracking.png",
        "fig4_joint1_error.png",
        "fig5_joint2_error.png",
        "fig6_joint1_torque.png",
        "fig7_joint2_torque.png",
        "fig8_joint1_weights.png",
        "fig9_joint2_weights.png",
    ]
    for p in paths:
        if p.suffix == ".png":
            img = mpimg.imread(p)
            assert img.shape[0] >= 400 and img.shape[1] >= 800
            # Not blank: axes, text and curves put dark pixels on a few % of the image.
            assert 0.01 < _ink_fraction(p) < 0.6, p.name
            # Coloured curves present (blue proposed / red conventional / node colours), not only greys.
            rgb = img[..., :3]
            assert (rgb.max(axis=-1) - rgb.min(axis=-1) > 0.3).mean() > 0.001, p.name
    summary = (d / "summary.md").read_text()
    assert "| proposed (robust NN) (`rbf_robust`) | joint1 |" in summary
    assert "| conventional robust (`robust`) | joint2 |" in summary
    assert "| PD (`pd`) | joint1 |" in summary
    assert "| joint1 | 33.3 % |" in summary and "| joint2 | 40.0 % |" in summary
    assert "fig9_joint2_weights.png" in summary


def test_run_report_entry_point_prints_paths(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = write_experiment(tmp_path / "exp", duration_s=4.0, rate_hz=50.0)
    assert run_report(str(d)) == 0
    out = capsys.readouterr().out.split()
    assert str(d / "summary.md") in out and len(out) == 9


def test_report_refuses_missing_inputs(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match=r"results\.json"):
        write_report(tmp_path)
    (tmp_path / "results.json").write_text("{}")
    (tmp_path / "traces").mkdir()
    with pytest.raises(ReportError, match="rbf_robust"):
        write_report(tmp_path)
    np.savez(tmp_path / "traces" / "robust.npz", t_s=np.zeros(3))
    with pytest.raises(ReportError, match="missing arrays"):
        write_report(tmp_path)


def test_summary_handles_missing_reduction_and_nan() -> None:
    md = summary_markdown(
        {
            "duration_s": 1.0,
            "controllers": {"robust": {"joints": [{"name": "joint1", "torque_rms_nm": float("nan")}]}},
        }
    )
    assert "| conventional robust (`robust`) | joint1 | n/a |" in md
    assert "not available" in md
