"""The design-loop example runs from the command line and writes its figure."""

import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_design_loop_quick(tmp_path):
    run = subprocess.run([sys.executable, str(EXAMPLES / "design_loop.py"), "--quick", "--out",
                          str(tmp_path)], check=True, timeout=120, capture_output=True, text=True)
    # The soft spring leaves the chassis too far out at 0.5 s; 7000 N/m is the first to hold.
    assert "smallest feasible Ks1: 7000.0 N/m (3 designs" in run.stdout
    rows = [line.split() for line in run.stdout.splitlines() if line.strip()[:4].isdigit()]
    assert [float(r[0]) for r in rows] == [6000.0, 7000.0, 8000.0]
    assert float(rows[0][1]) < 0 <= min(float(rows[1][1]), float(rows[1][2]))
    png = tmp_path / "design_loop.png"
    assert png.is_file() and png.stat().st_size > 20_000
    image = matplotlib.image.imread(png)
    assert image.shape[0] > 300 and image.shape[1] > 500
    assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50
