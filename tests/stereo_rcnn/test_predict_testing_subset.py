"""``predict --subset testing``: KITTI's benchmark images (``testing/``, no labels, no ImageSets)
give one result file per frame, as a submission needs."""

from __future__ import annotations

import numpy as np

from stereo_rcnn.cli import main
from tests.support.service import encode_png


def _testing_folder(root, scene):
    for sub in ("image_2", "image_3", "calib"):
        (root / "testing" / sub).mkdir(parents=True)
    black = encode_png(np.zeros_like(scene["left"]))
    for fid, (lb, rb) in {"000000": (scene["left_png"], scene["right_png"]), "000007": (black, black)}.items():
        (root / "testing" / "image_2" / f"{fid}.png").write_bytes(lb)
        (root / "testing" / "image_3" / f"{fid}.png").write_bytes(rb)
        (root / "testing" / "calib" / f"{fid}.txt").write_text(scene["calib"])


def test_predict_testing_subset_writes_every_frame(contract_model, scene, tmp_path, capsys) -> None:
    data = tmp_path / "kitti"
    _testing_folder(data, scene)
    out = tmp_path / "pred"
    assert main(["predict", "--model", str(contract_model), "--data", str(data), "--subset", "testing",
                 "--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("*.txt")) == ["000000.txt", "000007.txt"]
    lines = (out / "000000.txt").read_text().splitlines()
    assert len(lines) == 2 and all(len(line.split()) == 16 for line in lines)
    assert (out / "000007.txt").read_text() == ""  # the benchmark needs a file for every frame
    # the default subset is training, which this folder does not have: a one-line error
    capsys.readouterr()
    assert main(["predict", "--model", str(contract_model), "--data", str(data), "--out", str(tmp_path / "p2")]) == 2
    err = capsys.readouterr().err
    assert "training/image_2" in err and len(err.strip().splitlines()) == 1
