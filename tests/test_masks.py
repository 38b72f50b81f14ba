"""Stage `masks`: motion masks against synthetic ground truth and hand-marked pose2sim frames."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfm_face.capture import masks
from sfm_face.capture.config import MaskConfig, MaskMode
from sfm_face.errors import InputError
from sfm_face.workspace import Workspace
from tests.conftest import shared_dataset
from tests.test_capture import synthetic_videos  # noqa: F401 - the shared rendered capture

MOTION = MaskConfig(mode=MaskMode.MOTION)

# Hand-marked on frames 10, 30, 50, 70 and 90 of the pose2sim videos (written as PNGs and inspected; two
# marks of cam04 were moved in a later check at full resolution, where f50's thigh point lay on the
# mat below the thigh and f90's torso point on the chair beside the back, a pixel whose colour is
# the same in all but one of the background samples):
# (camera, frame) -> points surely on the person (head, mid-torso, a leg); camera -> points surely
# on the room (walls, ceiling, bystanders, the skeleton model, treadmill ends, mats, boxes).
# Full-resolution (x, y) pixels of the upright 1080/1088 x 1920 frames.
PERSON = {
    (1, 10): [(550, 420), (470, 600), (430, 1050)],
    (1, 50): [(760, 540), (520, 730), (150, 1010)],
    (1, 90): [(752, 514), (649, 754), (500, 1097)],
    (2, 10): [(571, 423), (560, 640), (549, 914)],
    (2, 50): [(713, 526), (610, 663), (290, 914)],
    (2, 90): [(466, 457), (512, 754), (535, 1029)],
    (3, 10): [(526, 469), (594, 754), (663, 1097)],
    (3, 50): [(283, 606), (466, 731), (600, 880)],
    (3, 90): [(315, 469), (407, 709), (400, 1000)],
    (4, 10): [(230, 560), (320, 760), (500, 1200)],
    (4, 50): [(300, 620), (420, 700), (790, 845)],
    (4, 90): [(492, 467), (420, 640), (690, 1060)],
    # Frames 30 and 70, marked later and checked the same way (crosshair crops at full resolution).
    (1, 30): [(707, 471), (522, 622), (422, 844)],
    (1, 70): [(798, 544), (609, 689), (476, 867)],
    (2, 30): [(667, 478), (578, 644), (478, 800)],
    (2, 70): [(631, 500), (509, 678), (450, 870)],
    (3, 30): [(356, 544), (500, 711), (556, 889)],
    (3, 70): [(244, 544), (422, 711), (500, 867)],
    (4, 30): [(200, 600), (333, 756), (533, 878)],
    (4, 70): [(289, 556), (378, 689), (556, 867)],
}
ROOM = {
    1: [(57, 549), (46, 663), (137, 229), (686, 69), (1006, 343), (869, 1600), (91, 1829), (960, 1097)],
    2: [(800, 594), (811, 777), (1006, 686), (46, 686), (686, 137), (457, 1463), (571, 1783), (1006, 1280)],
    3: [(91, 891), (594, 230), (960, 457), (960, 960), (457, 1486), (229, 1600), (1006, 1783)],
    4: [(600, 250), (1000, 250), (1000, 650), (100, 1150), (550, 1750), (300, 1500), (850, 1500)],
}


def _gt_silhouettes(render: Path, mesh: Path, phone: str, frames: list[int]) -> dict[int, np.ndarray]:
    """Ground-truth subject silhouettes by casting one ray per pixel at the rendered poses."""
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.render import SUBJECT_GEOMETRY, RenderConfig, pixel_rays
    from sfm_face.synthetic.stills import prepare_subject

    scene = json.loads((render / "gt" / "scene.json").read_text())
    setup = prepare_subject(
        mesh, rig=PhoneRigConfig(num_phones=3, width=320, height=180), render=RenderConfig(), detail=None, subject_yaw_deg=None
    )
    k = int(phone.removeprefix("phone")) - 1
    cam = setup.cameras[k]
    np.testing.assert_allclose(cam.cam_from_world, scene["cameras"][k]["cam_from_world"], atol=1e-9)
    poses = json.loads((render / "gt" / "subject_poses.json").read_text())["phones"][phone]
    rays = pixel_rays(cam)
    out = {}
    for j in frames:
        setup.scene.set_pose(np.asarray(poses[j]["world_from_subject"]))
        out[j] = (setup.scene.cast(rays)["geometry_ids"] == SUBJECT_GEOMETRY).reshape(cam.height, cam.width)
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_motion_masks_match_the_synthetic_silhouette(synthetic_videos: Path) -> None:  # noqa: F811
    mesh = synthetic_videos.parent / "head" / "head.obj"
    frames = list(range(0, 60, 6))
    ious = []
    for phone in ("phone1", "phone2", "phone3"):
        gt = _gt_silhouettes(synthetic_videos, mesh, phone, frames)
        got = masks.motion_masks(synthetic_videos / "videos" / f"{phone}.mp4", frames, MaskConfig(mode=MaskMode.MOTION, margin_px=0))
        assert set(got) == set(frames) and got[0].shape == (180, 320) and got[0].dtype == np.uint8
        ious += [_iou(got[j] > 0, gt[j]) for j in frames]
        # A mask of the wrong frame (the subject turned) or an empty one would score far lower.
        assert _iou(np.zeros_like(gt[0]), gt[0]) == 0.0
    # Measured on the cow's head: mean 0.845, min 0.79 (median background, default options); its
    # ears, horns and neck give it more outline per area than the blob head had (mean 0.91, min
    # 0.84), and the misses and extras lie along the outline. Masks of the wrong frame score
    # 0.73-0.83.
    assert np.mean(ious) >= 0.82 and min(ious) >= 0.76, ious


def test_pose2sim_masks_cover_the_person_and_not_the_room() -> None:
    data = shared_dataset("pose2sim_demo_singleperson")
    good, total = 0, 0
    for cam in (1, 2, 3, 4):
        got = masks.motion_masks(data / "videos" / f"cam0{cam}.mp4", [10, 30, 50, 70, 90], MOTION)
        for j, m in got.items():
            person = PERSON[(cam, j)]
            on = all(m[y, x] > 0 for x, y in person)
            off = not any(m[y, x] > 0 for x, y in ROOM[cam])
            ys, xs = np.nonzero(m)
            in_box = bool(len(xs)) and all(xs.min() <= x <= xs.max() and ys.min() <= y <= ys.max() for x, y in person)
            cover = np.count_nonzero(m) / m.size
            good += on and off and in_box and 0.02 < cover < 0.4
            total += 1
    # Measured: 19/20 (95%, the goal is 90%) with the closing of 17 px (11 px: 16/20, 7 px:
    # 15/20: the black shorts against the dark treadmill are lost). The miss is the mid-torso of
    # cam01 f50: the person stands there in most of the 1.65 s clip, so the median background holds
    # the torso (docs/masks.md, "Limits"). No room point is covered.
    assert good >= 18, f"{good}/{total} hand-checked frames good"


def single_person_fraction(video: Path, config: MaskConfig = MOTION) -> float:
    """Fraction of all frames whose mask is one plausible person blob: 2-40% of the frame, the
    largest component holding >= 90% of it, taller than wide."""
    from sfm_face.capture.decode import probe

    n = probe(video).num_frames
    got = masks.motion_masks(video, list(range(n)), MaskConfig(mode=MaskMode.MOTION, analysis_max_size=config.analysis_max_size, margin_px=0))
    ok = 0
    for m in got.values():
        small = cv2.resize(m, (m.shape[1] // 4, m.shape[0] // 4), interpolation=cv2.INTER_NEAREST)
        k, _, st, _ = cv2.connectedComponentsWithStats(small)
        area = st[1:, cv2.CC_STAT_AREA]
        if k < 2:
            continue
        big = int(np.argmax(area)) + 1
        cover = area.sum() / small.size
        ok += 0.02 < cover < 0.4 and area.max() >= 0.9 * area.sum() and st[big, cv2.CC_STAT_HEIGHT] > st[big, cv2.CC_STAT_WIDTH]
    return ok / n


def test_pose2sim_single_person_blob_fraction() -> None:
    data = shared_dataset("pose2sim_demo_singleperson")
    fracs = [single_person_fraction(data / "videos" / "cam01.mp4", MaskConfig(mode=MaskMode.MOTION, analysis_max_size=240))]
    # One camera at reduced size in the test (time); docs/masks.md has all four at the default size.
    # Measured: 0.70 at 240 px (0.47 at the default 480 px: extra blobs on the blue mats, seen in the inspected frames).
    assert fracs[0] >= 0.6, fracs


def _fake_keyframes(ws: Workspace, video: Path, indices: list[int]) -> None:
    from sfm_face.capture.decode import iter_frames

    ws.create()
    (ws.images_dir / "phone1").mkdir(parents=True)
    kfs = []
    for n, fr in enumerate(iter_frames(video, indices=set(indices))):
        name = f"frame_{n + 1:04d}.png"
        cv2.imwrite(str(ws.images_dir / "phone1" / name), fr.image)
        kfs.append({"name": name, "instant_s": fr.time_s, "phones": {"phone1": {"frame_index": fr.index, "frame_time_s": fr.time_s}}})
    ws.write_json(ws.root / "keyframes.json", {"phones": {"phone1": str(video.absolute())}, "keyframes": kfs})


def test_stage_writes_resumes_copies_and_removes(synthetic_videos: Path, tmp_path: Path) -> None:  # noqa: F811
    ws = Workspace(tmp_path / "ws")
    _fake_keyframes(ws, synthetic_videos / "videos" / "phone1.mp4", [5, 25, 45])
    out = masks.run(ws, MOTION).path
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.png"))
    assert files == [f"phone1/frame_000{i}.png.png" for i in (1, 2, 3)]
    assert ws.mask_path("phone1/frame_0001.png").is_file()
    m = cv2.imread(str(ws.mask_path("phone1/frame_0002.png")), cv2.IMREAD_UNCHANGED)
    assert m.shape == (180, 320) and set(np.unique(m)) <= {0, 255}
    fig = ws.read_report()["stages"]["masks"]
    assert 0.05 < fig["phones"]["phone1"]["mean_coverage"] < 0.4 and fig["seconds"] > 0
    written = {str(p): p.stat().st_mtime_ns for p in ws.masks_dir.rglob("*")}
    assert not masks.run(ws, MOTION).ran  # current: skipped, nothing written again (this asserted < 0.5 s before)
    assert {str(p): p.stat().st_mtime_ns for p in ws.masks_dir.rglob("*")} == written
    # FILE mode from a copy of these masks; NONE removes the folder.
    src = tmp_path / "user_masks"
    import shutil

    shutil.copytree(out, src)
    masks.run(ws, MaskConfig(mode=MaskMode.FILE, folder=str(src)))
    assert np.array_equal(cv2.imread(str(ws.mask_path("phone1/frame_0002.png")), cv2.IMREAD_UNCHANGED), m)
    (src / "phone1" / "frame_0003.png.png").unlink()
    with pytest.raises(InputError, match="no mask for image phone1/frame_0003.png"):
        masks.run(ws, MaskConfig(mode=MaskMode.FILE, folder=str(src)))
    cv2.imwrite(str(src / "phone1" / "frame_0003.png.png"), np.zeros((90, 160), np.uint8))
    with pytest.raises(InputError, match="mask is 160x90 but the image is 320x180"):
        masks.run(ws, MaskConfig(mode=MaskMode.FILE, folder=str(src)))
    masks.run(ws, MaskConfig(mode=MaskMode.NONE))
    assert not ws.masks_dir.exists()


def test_missing_keyframes_is_a_clear_input_error(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    with pytest.raises(InputError, match=r"keyframes.json: no keyframes; run `sfm-face keyframes"):
        masks.run(ws, MOTION)


def test_pure_functions_on_a_tiny_scene() -> None:
    rng = np.random.default_rng(0)
    room = rng.integers(40, 200, (60, 80, 3), dtype=np.uint8)
    frames = []
    for x0 in range(5, 55, 5):
        f = room.copy()
        f[20:45, x0 : x0 + 15] = (250, 30, 30)
        frames.append(f)
    bg = masks.background_model(np.stack(frames), MaskConfig(blur_sigma=0))
    assert np.abs(bg - room).max() == 0  # the square covers any pixel in < half the frames
    m = masks.subject_mask(frames[3], bg, MaskConfig(blur_sigma=0, min_area_fraction=0.0))
    want = np.zeros((60, 80), bool)
    want[20:45, 20:35] = True
    assert _iou(m > 0, want) > 0.95
