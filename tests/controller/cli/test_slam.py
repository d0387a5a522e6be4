"""`cleanfleet slam` and `cleanfleet slam-eval` end to end on a synthetic CARMEN log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.cli import main
from controller.localization.occupancy import load_map
from controller.localization.se2 import between
from controller.localization.synthetic import cast, loop_path, loop_world, noisy_odometry


def test_slam_then_eval(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    world = loop_world()
    truth = loop_path(laps=0.35, step=0.1)
    rng = np.random.default_rng(7)
    odom = noisy_odometry(truth, 0.05, 0.03, rng, rot_bias=0.05)
    lines, stamps = [], []
    for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
        r = cast(world, p, noise=0.01, rng=rng).ranges
        r = np.where(np.isnan(r), 81.83, np.round(r, 3))
        stamp = f"{1000 + 0.1 * k:.6f}"
        stamps.append(stamp)
        rs = " ".join(f"{v:g}" for v in r)
        lines.append(f"ODOM {o[0]:.6f} {o[1]:.6f} {o[2]:.6f} 0 0 0 {stamp} nohost {stamp}")
        lines.append(
            f"FLASER 180 {rs} {o[0]:.6f} {o[1]:.6f} {o[2]:.6f} {o[0]:.6f} {o[1]:.6f} {o[2]:.6f} "
            f"{stamp} nohost {stamp}"
        )
    log = tmp_path / "sim.clf"
    log.write_text("\n".join(lines) + "\n")
    rel = tmp_path / "sim.relations"
    with rel.open("w") as f:
        for i in range(0, len(truth) - 20, 5):
            d = between(truth[i], truth[i + 20])
            f.write(f"{stamps[i]} {stamps[i + 20]} {d[0]:.6f} {d[1]:.6f} 0 0 0 {d[2]:.6f}\n")
    out = tmp_path / "poses.txt"
    args = ["slam", str(log), "--out", str(out), "--map", str(tmp_path / "m.yaml")]
    assert main([*args, "--max-range", "5.6"]) == 0  # the simulated laser is a URG-04LX
    err = capsys.readouterr().err
    assert "100%" in err and "real time" in err
    rows = out.read_text().splitlines()
    assert [r.split()[0] for r in rows] == stamps  # one line per scan, stamps verbatim
    occ, res, _ = load_map(tmp_path / "m.yaml")
    assert res == pytest.approx(0.05) and (occ == 100).any() and (occ == 0).any()
    assert main(["slam-eval", str(out), str(rel), "--json"]) == 0
    got = capsys.readouterr().out
    assert '"relations": ' in got
    import json

    ours = json.loads(got)
    (tmp_path / "odo.txt").write_text(
        "".join(f"{s} {o[0]} {o[1]} {o[2]}\n" for s, o in zip(stamps, odom, strict=True))
    )
    assert main(["slam-eval", str(tmp_path / "odo.txt"), str(rel), "--json"]) == 0
    odo = json.loads(capsys.readouterr().out)
    assert ours["trans_mean_m"] < odo["trans_mean_m"]
    assert main(["slam-eval", str(tmp_path / "odo.txt"), str(tmp_path / "m.yaml")]) == 1


def test_slam_eval_tolerance_breakdown_and_picture(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    truth = loop_path(laps=0.3, step=0.2)
    stamps = [f"{1134864648.0 + 0.2 * k + 0.000004:.6f}" for k in range(len(truth))]
    (tmp_path / "p.txt").write_text(
        "".join(
            f"{s} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}\n" for s, p in zip(stamps, truth, strict=True)
        )
    )
    rel = tmp_path / "r.relations"
    # Relation stamps to 5 decimals, as one published relations file writes them.
    rel.write_text(
        "".join(
            f"{float(stamps[i]):.5f} {float(stamps[i + 3]):.5f} "
            + " ".join(f"{v:.6f}" for v in between(truth[i], truth[i + 3])[:2])
            + f" 0 0 0 {between(truth[i], truth[i + 3])[2]:.6f}\n"
            for i in range(len(truth) - 3)
        )
    )
    png = tmp_path / "e.png"
    assert main(["slam-eval", str(tmp_path / "p.txt"), str(rel), "--picture", str(png)]) == 0
    out = capsys.readouterr().out
    assert "0.0000 ± 0.0000 m" in out and "minute   0" in out and "0-1 s:    47" in out
    assert png.read_bytes()[:4] == b"\x89PNG"
    # With no tolerance the 4 µs difference is an error that names the stamp.
    assert main(["slam-eval", str(tmp_path / "p.txt"), str(rel), "--tolerance", "0"]) == 1
    assert f"{float(stamps[0]):.5f}" in capsys.readouterr().err
