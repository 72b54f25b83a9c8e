"""The synthetic generator's sensor option: which sensor models record each view."""

from __future__ import annotations

import json

import pytest

from tdcnet_jax.data.synthetic import scenes


def test_one_sensor_writes_only_its_views_identical_to_a_two_sensor_run(tmp_path):
    both = scenes.GeneratorConfig(num_scenes=2, seed=4, render_size=(45, 80),
                                  min_transparent_pixels=1)
    l515 = scenes.GeneratorConfig(num_scenes=2, seed=4, render_size=(45, 80),
                                  min_transparent_pixels=1, sensors=("L515",))
    scenes.generate_raw(tmp_path / "both", both, workers=1)
    meta = scenes.generate_raw(tmp_path / "l515", l515, workers=1)
    assert meta["generator"]["sensors"] == ["L515"] and "sensors" not in both.to_json()
    for scene in (1, 2):
        scene_meta = json.loads((tmp_path / "l515" / f"scene{scene}" / "metadata.json")
                                .read_text())
        assert scene_meta["D435_valid_perspective_list"] == []
        assert scene_meta["L515_valid_perspective_list"] == [0]
        view = tmp_path / "l515" / f"scene{scene}" / "0"
        assert sorted(p.name for p in view.iterdir()) == [
            "depth2-gt-mask.png", "depth2-gt.png", "depth2.png", "rgb2.png"]
        for p in view.iterdir():  # the L515's own random stream: the same bytes
            assert p.read_bytes() == (tmp_path / "both" / f"scene{scene}" / "0" /
                                      p.name).read_bytes()


def test_unknown_sensor_is_refused():
    with pytest.raises(ValueError, match="GeneratorConfig.sensors"):
        scenes.GeneratorConfig(sensors=("D455",))


def test_prepare_writes_one_sensor_as_an_rgbd_folder_with_its_failure_kind(tmp_path, capsys):
    import json

    import cv2
    import numpy as np

    from tdcnet_jax.commands import prepare as prepare_command

    folders = {}
    for glass in ("holes", "see_through"):
        folders[glass] = tmp_path / glass
        argv = ["--dataset", "synthetic", "--rgbd_folder", str(folders[glass]), "--sensors",
                "l515", "--glass", glass, "--num_scenes", "3", "--seed", "1"]
        assert prepare_command.main(argv) == 0
        assert f"frames ({glass}) in {folders[glass]}" in capsys.readouterr().out
    camera = json.loads((folders["holes"] / "camera.json").read_text())
    assert (camera["width"], camera["height"]) == (320, 240)
    frames = sorted(p.relative_to(folders["holes"]) for p in folders["holes"].rglob("*.png"))
    assert frames and frames == sorted(p.relative_to(folders["see_through"])
                                       for p in folders["see_through"].rglob("*.png"))
    for path in (p for p in frames if p.parts[1] == "depth"):
        def read(glass, kind, path=path):
            return cv2.imread(str(folders[glass] / path.parts[0] / kind / path.name),
                              cv2.IMREAD_UNCHANGED)
        mask = read("holes", "mask") > 0
        gt = read("holes", "depth_gt")
        np.testing.assert_array_equal(read("see_through", "depth_gt"), gt)  # one scene
        holes, through = read("holes", "depth")[mask], read("see_through", "depth")[mask]
        assert (holes == 0).mean() > 0.3  # a stereo camera loses depth on the glass
        # a time-of-flight one reads through it: returns (but its own dropouts) behind the glass
        assert (through > 0).mean() > 0.95 and (through > gt[mask]).mean() > 0.9
    # bad choices end with one line, before anything is written
    assert prepare_command.main(["--dataset", "synthetic", "--rgbd_folder",
                                 str(tmp_path / "x"), "--sensors", "D435,L515"]) == 2
    assert prepare_command.main(["--dataset", "synthetic", "--rgbd_folder",
                                 str(folders["holes"]), "--sensors", "l515"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "one sensor" in err[0] and "not empty" in err[1]
    assert not (tmp_path / "x").exists()
