"""The example scripts run from the command line and write their figures."""

import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_tube_quarter_car(tmp_path):
    # A small tube keeps the test fast; the script's defaults are the paper's.
    subprocess.run([sys.executable, str(EXAMPLES / "tube_quarter_car.py"), "--out",
                    str(tmp_path), "--n", "300", "--points", "51"], check=True, timeout=120)
    png = tmp_path / "tube_quarter_car.png"
    assert png.is_file() and png.stat().st_size > 20_000
    image = matplotlib.image.imread(png)
    assert image.shape[0] > 300 and image.shape[1] > 600
    # Not blank: many distinct colours (gray tube, cyan lines, red circle, text).
    assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50
