"""`ttsjax scene list|show|export`: output, user errors, and the exported depth against mujoco.mj_ray."""

import mujoco
import numpy as np

from ttsjax.cli import scene as scene_cli
from ttsjax.world import episodes as E

SPLIT = "ci_ts" if E.split_path("ci_ts").exists() else "ts"
RES = 16


def test_list_one_line_per_episode(capsys):
    assert scene_cli.main(["list", SPLIT]) == 0
    lines = capsys.readouterr().out.splitlines()
    eps = E.load_split(SPLIT)
    assert len(lines) == len(eps)
    for line, e in zip(lines, eps, strict=True):
        cols = line.split()
        assert cols[0] == e.episode_id and cols[1] == e.scene and cols[2] == e.target.type
        assert cols[3] == f"{e.reference_length:.1f}" and cols[-1] == e.difficulty


def test_user_errors_exit_2(capsys):
    assert scene_cli.main(["list", "no_such_split"]) == 2
    err = capsys.readouterr().err
    assert "no_such_split" in err and "Traceback" not in err
    for name in E.SPLITS:
        assert name in err
    n = len(E.load_split(SPLIT))
    assert scene_cli.main(["show", f"{SPLIT}/{n}", "--out", "unused.png"]) == 2
    err = capsys.readouterr().err
    assert "out of range" in err and f"0..{n - 1}" in err
    assert scene_cli.main(["export", "nosplit", "--out", "unused.xml"]) == 2
    assert "<split>/<index>" in capsys.readouterr().err


def test_show_writes_png(tmp_path):
    out = tmp_path / "ep.png"
    assert scene_cli.main(["show", f"{SPLIT}/1", "--out", str(out), "--resolution", str(RES)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    from ttsjax.viz import topdown

    img = matplotlib.image.imread(out)[..., :3]          # what the figure shows, not just that a file exists
    h, w = img.shape[:2]
    close_up = img[int(0.1 * h):int(0.6 * h), int(0.43 * w):int(0.76 * w)]   # the middle panel, legend excluded
    has = lambda part, rgba, tol=0.06: int(np.sum(np.all(np.abs(part - np.array(rgba[:3])) < tol, -1)))  # noqa: E731
    ep = E.load_split(SPLIT)[1]
    assert has(close_up, topdown.TARGET_RGBA) > 30        # the target (its marker and footprint) in the close-up
    assert (has(close_up, topdown.DISTRACTOR_RGBA) > 30) == bool(ep.distractors)
    gray = img[int(0.7 * h):int(0.94 * h), : int(0.9 * w)]                   # the five depth panels
    assert len(np.unique(np.round(gray.reshape(-1, 3), 2), axis=0)) > 10       # several depth levels shown


def test_export_mjcf_and_depth_match_mj_ray(tmp_path):
    ep = E.load_split(SPLIT)[0]
    xml, npz = tmp_path / "ep.xml", tmp_path / "ep.npz"
    assert scene_cli.main(["export", f"{SPLIT}/0", "--out", str(xml), "--depth", str(npz),
                           "--resolution", str(RES)]) == 0
    m = mujoco.MjModel.from_xml_string(xml.read_text())
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    uav = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "uav")
    assert uav > 0
    np.testing.assert_allclose(d.xpos[uav], ep.start_pos, atol=1e-9)
    body_x = d.xmat[uav].reshape(3, 3)[:, 0]
    np.testing.assert_allclose(body_x, [np.cos(ep.start_yaw), np.sin(ep.start_yaw), 0.0], atol=1e-9)

    z = np.load(npz)
    assert z["depth"].shape == (5, RES, RES) and z["depth"].dtype == np.float32
    assert z["cam_pos"].shape == (5, 3) and z["cam_mat"].shape == (5, 3, 3) and z["fovy"].shape == (5,)
    assert int(z["resolution"]) == RES
    np.testing.assert_allclose(z["cam_pos"], np.tile(ep.start_pos, (5, 1)))
    # front looks along the heading, down along -z (camera -z axis)
    heading = [np.cos(ep.start_yaw), np.sin(ep.start_yaw), 0.0]
    np.testing.assert_allclose(-z["cam_mat"][0][:, 2], heading, atol=1e-9)
    np.testing.assert_allclose(-z["cam_mat"][4][:, 2], [0, 0, -1], atol=1e-9)

    # independent reference: one mj_ray per pixel centre on the exported model, the uav body excluded
    h = w = RES
    ref = np.empty((5, h, w))
    gid = np.zeros(1, np.int32)
    for v in range(5):
        t = np.tan(np.radians(z["fovy"][v]) / 2)
        for i in range(h):
            for j in range(w):
                dv = np.array([((j + 0.5) / w * 2 - 1) * t, (1 - (i + 0.5) / h * 2) * t, -1.0])
                dv /= np.linalg.norm(dv)
                r = mujoco.mj_ray(m, d, z["cam_pos"][v], z["cam_mat"][v] @ dv, None, 1, uav, gid)
                ref[v, i, j] = 100.0 if (r < 0 or r > 100.0) else r
    assert (ref < 100).mean() > 0.3  # the scene is actually seen, not only sky
    assert np.abs(z["depth"] - ref).max() <= 1e-3


def test_wired_into_ttsjax_cli(capsys):
    from ttsjax import cli

    assert cli.main(["scene", "list", SPLIT]) == 0
    assert len(capsys.readouterr().out.splitlines()) == len(E.load_split(SPLIT))
    assert cli.main(["scene", "list", "bogus"]) == 2
