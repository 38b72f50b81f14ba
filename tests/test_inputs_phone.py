"""The files phones make: EXIF-rotated JPEGs, HEIC photos, portrait and landscape in one folder,
rotated videos, 10-bit HDR HEVC. Each is staged or decoded upright, once (docs/inputs.md)."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import av
import cv2
import numpy as np
import pycolmap
import pytest
from PIL import Image
from typer.testing import CliRunner

from sfm_face.capture.decode import iter_frames, probe, tone_map_hdr
from sfm_face.cli import app
from sfm_face.config import CameraMode
from sfm_face.errors import InputError
from sfm_face.images import ORIENTATION_TRANSPOSE, collect_images
from sfm_face.sfm.database import camera_groups
from sfm_face.sparse import stage_images
from sfm_face.workspace import Workspace

pillow_heif = pytest.importorskip("pillow_heif")
pillow_heif.register_heif_opener()

#: The transpose that undoes each orientation's: what a phone stores, given the upright picture.
INVERSE = {o: ORIENTATION_TRANSPOSE[{6: 8, 8: 6}.get(o, o)] for o in ORIENTATION_TRANSPOSE}


def smooth_texture(seed: int, size: tuple[int, int] = (320, 240)) -> np.ndarray:
    """(H, W, 3) uint8 RGB blobs with a red marker in the top-left corner (shows which way is up).

    Smooth (no per-pixel noise), so HEVC at a phone's quality keeps it to a few grey levels.
    """
    rng = np.random.default_rng(seed)
    w, h = size
    img = cv2.resize(rng.integers(0, 255, (h // 10, w // 10, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    img[:20, :30] = (230, 20, 20)
    return img


def save_rotated_jpeg(path: Path, upright: np.ndarray, orientation: int, *, camera: bool = True) -> None:
    """What a phone writes: the stored (sideways) pixels and the EXIF Orientation that shows them upright.

    ``camera``: with the phone's make, model (COLMAP's camera key) and 35 mm focal length.
    """
    exif = Image.Exif()
    if camera:
        exif[0x010F], exif[0x0110] = "Google", "Pixel 8"
        exif.get_ifd(0x8769)[0xA405] = 26  # FocalLengthIn35mmFilm
    if orientation != 1:
        exif[0x0112] = orientation
    im = Image.fromarray(upright)
    stored = im.transpose(INVERSE[orientation]) if orientation != 1 else im
    stored.save(path, quality=95, exif=exif)


def _upright_as_opencv_shows(path: Path) -> np.ndarray:
    """The source as OpenCV shows it (it applies the EXIF orientation), RGB."""
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_exif_rotated_jpegs_are_staged_upright_once_and_recorded(tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    up = smooth_texture(0)
    for o in range(1, 9):
        save_rotated_jpeg(photos / f"IMG_{o:04d}.JPG", up, o)
    ws = Workspace(tmp_path / "ws")
    names = stage_images(photos, ws)
    assert names == ["IMG_0001.JPG"] + [f"IMG_{o:04d}.png" for o in range(2, 9)]
    assert (ws.images_dir / "IMG_0001.JPG").is_symlink()  # upright already: linked, not copied
    copies = ws.read_json(ws.images_record_path)["copies"]
    assert sorted(copies) == names[1:]
    for o in range(2, 9):
        name, src = f"IMG_{o:04d}.png", photos / f"IMG_{o:04d}.JPG"
        staged = ws.images_dir / name
        assert not staged.is_symlink()
        assert copies[name]["orientation"] == o and copies[name]["source"] == str(src)
        # Every reader sees the same upright pixels: OpenCV applying EXIF, OpenCV ignoring it, pycolmap.
        default = cv2.imread(str(staged), cv2.IMREAD_COLOR)
        ignoring = cv2.imread(str(staged), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        assert np.array_equal(default, ignoring), o
        bitmap = pycolmap.Bitmap.read(str(staged), False)
        assert (bitmap.width, bitmap.height) == (320, 240), o
        # Lossless: exactly the pixels OpenCV decodes from the rotated source (JPEG's own loss aside).
        got = cv2.cvtColor(default, cv2.COLOR_BGR2RGB)
        assert np.abs(got.astype(int) - _upright_as_opencv_shows(src)).max() <= 1, o
        assert np.abs(got.astype(int) - up).mean() < 2.0, o  # and it is the upright picture
        assert got[5, 5, 0] > 180 and got[5, 5, 2] < 80, o  # the red marker is top-left
        # The EXIF travels along (COLMAP's camera model and focal prior), its orientation reset to 1.
        assert bitmap.exif_camera_model().startswith("Google-Pixel 8-26"), o
        assert Image.open(staged).getexif().get(0x0112) == 1
    fig = ws.read_report()["stages"]["images"]
    assert fig["exif_rotated"] == 7 and fig["upright_copies"] == 7 and fig["sizes"] == ["320x240"]

    # A rerun with nothing changed rewrites nothing; a source made upright is linked again.
    before = {n: (ws.images_dir / n).stat().st_mtime_ns for n in names[1:]}
    assert stage_images(photos, ws) == names
    assert {n: (ws.images_dir / n).stat().st_mtime_ns for n in names[1:]} == before
    assert ws.read_report()["stages"]["images"]["copies_made"] == 0
    (photos / "IMG_0006.JPG").unlink()
    save_rotated_jpeg(photos / "IMG_0006.png", up, 1)
    names2 = stage_images(photos, ws)
    assert "IMG_0006.png" in names2 and (ws.images_dir / "IMG_0006.png").is_symlink()
    assert "IMG_0006.png" not in ws.read_json(ws.images_record_path)["copies"]


def test_masks_of_a_rotated_photo_follow_it(tmp_path: Path) -> None:
    photos, masks = tmp_path / "photos", tmp_path / "masks"
    photos.mkdir()
    masks.mkdir()
    up = smooth_texture(1)
    save_rotated_jpeg(photos / "a.jpg", up, 6)
    save_rotated_jpeg(photos / "b.jpg", up, 6)
    upright_mask = np.zeros((240, 320), np.uint8)
    upright_mask[:, :100] = 255
    cv2.imwrite(str(masks / "a.jpg.png"), upright_mask)  # drawn on the photo as viewers show it
    cv2.imwrite(str(masks / "b.jpg.png"), np.ascontiguousarray(np.rot90(upright_mask, 1)))  # on the stored, sideways grid
    ws = Workspace(tmp_path / "ws")
    stage_images(photos, ws, masks_folder=masks)
    for name in ("a.png", "b.png"):
        m = cv2.imread(str(ws.mask_path(name)), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(m, upright_mask), name


def test_heic_is_staged_as_its_upright_png_twin(tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    up = smooth_texture(2)
    Image.fromarray(up).save(photos / "IMG_0001.HEIC", quality=90)
    # An iPhone's portrait HEIC: sideways pixels with an irot property (and EXIF 6); libheif turns it, once.
    sideways = Image.fromarray(up).transpose(INVERSE[6])
    exif = Image.Exif()
    exif[0x0112] = 6
    sideways.info["exif"] = exif.tobytes()
    sideways.save(photos / "IMG_0002.heic", quality=90)
    save_rotated_jpeg(photos / "IMG_0003.jpg", up, 1)
    images = {im.name: im for im in collect_images(photos)}
    assert (images["IMG_0002.heic"].width, images["IMG_0002.heic"].height) == (320, 240)
    ws = Workspace(tmp_path / "ws")
    names = stage_images(photos, ws)
    assert names == ["IMG_0001.png", "IMG_0002.png", "IMG_0003.jpg"]
    for name in ("IMG_0001.png", "IMG_0002.png"):
        bgr = cv2.imread(str(ws.images_dir / name))
        assert bgr.shape == up.shape, name
        # HEVC is lossy: measured 0.24 grey levels of luma, 4.3 levels of RGB (4:2:0 chroma, as phones write it).
        luma = np.abs(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(int) - cv2.cvtColor(up, cv2.COLOR_RGB2GRAY)).mean()
        assert luma < 1.0, (name, luma)
        assert np.abs(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(int) - up).mean() < 6.0, name
    copies = ws.read_json(ws.images_record_path)["copies"]
    assert copies["IMG_0001.png"]["format"] == "HEIF" and copies["IMG_0002.png"]["orientation"] == 1
    assert ws.read_report()["stages"]["images"]["heif"] == 2


def test_a_heic_and_a_png_of_one_stem_are_refused(tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(smooth_texture(3)).save(photos / "IMG_0001.heic")
    Image.fromarray(smooth_texture(4)).save(photos / "IMG_0001.png")
    with pytest.raises(InputError, match=r"IMG_0001.png: would enter the workspace as IMG_0001.png, like IMG_0001.heic; rename"):
        stage_images(photos, Workspace(tmp_path / "ws"))


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_a_heic_libheif_cannot_decode_is_one_line_and_nothing_is_lost(tmp_path: Path, damage: str) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(smooth_texture(5)).save(photos / "good.heic")
    save_rotated_jpeg(photos / "b.jpg", smooth_texture(6), 6)
    data = (photos / "good.heic").read_bytes()
    bad = data[: len(data) * 3 // 4] if damage == "truncated" else b"\0\0\0\x18ftypheic" + bytes(200)
    (photos / "bad.heic").write_bytes(bad)
    ws = tmp_path / "ws"
    result = CliRunner().invoke(app, ["sparse", str(photos), "-o", str(ws)])
    out = result.output
    assert result.exit_code == 2, out
    assert "Traceback" not in out and "error:" in out
    assert len([line for line in out.splitlines() if line.strip()]) == 1, out  # libheif's own message has line breaks
    flat = out
    for words in ("bad.heic", "cannot decode this HEIF photo", "convert it to JPEG", "update pillow-heif"):
        assert words in flat, out
    assert (photos / "bad.heic").read_bytes() == bad and (photos / "good.heic").read_bytes() == data  # the inputs untouched
    assert not any(p.name.startswith(".") and ".tmp" in p.name for p in ws.rglob("*"))  # no half-written copy


def test_portrait_and_landscape_photos_of_one_phone_get_one_camera_per_size(tmp_path: Path) -> None:
    """One phone held both ways: same EXIF model, upright sizes 320x240 and 240x320 -> two cameras."""
    photos = tmp_path / "photos"
    photos.mkdir()
    save_rotated_jpeg(photos / "land1.jpg", smooth_texture(7), 1)
    save_rotated_jpeg(photos / "land2.jpg", smooth_texture(8), 1)
    save_rotated_jpeg(photos / "port1.jpg", smooth_texture(9, (240, 320)), 6)  # stored 320x240, shown 240x320
    save_rotated_jpeg(photos / "port2.jpg", smooth_texture(10, (240, 320)), 8)
    ws = Workspace(tmp_path / "ws")
    names = stage_images(photos, ws)
    groups = camera_groups(ws, names, CameraMode.AUTO)
    assert sorted(map(sorted, groups)) == [["land1.jpg", "land2.jpg"], ["port1.png", "port2.png"]]
    assert ws.read_report()["stages"]["images"]["sizes"] == ["240x320", "320x240"]


def test_rotated_photo_inside_the_workspace_images_folder_is_refused(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws")
    ws.images_dir.mkdir(parents=True)
    save_rotated_jpeg(ws.images_dir / "a.jpg", smooth_texture(11), 1)
    save_rotated_jpeg(ws.images_dir / "b.jpg", smooth_texture(12), 6)
    with pytest.raises(InputError, match="b.jpg: EXIF orientation 6 .* in the workspace's own images folder"):
        stage_images(ws.images_dir, ws)


# ---------------------------------------------------------------------------------------- videos
def _write_clip(path: Path, frames: list[np.ndarray], *, codec: str = "libx264", pix_fmt: str = "yuv420p",
                options: dict[str, str] | None = None) -> Path:
    h, w = frames[0].shape[:2]
    if frames[0].dtype == np.uint16:
        h = h * 2 // 3  # the luma plane's rows, the chroma planes' below
    with av.open(str(path), "w") as out:
        s = out.add_stream(codec, rate=30)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        s.options = options or {}
        for i, img in enumerate(frames):
            if img.dtype == np.uint16:  # 10-bit Y'CbCr planes, (H * 3 / 2, W) as FFmpeg's yuv420p10le
                f = av.VideoFrame(w, h, pix_fmt)
                planes = (img[:h], img[h : h + h // 4].reshape(h // 2, w // 2), img[h + h // 4 :].reshape(h // 2, w // 2))
                for plane, a in zip(f.planes, planes, strict=True):
                    buf = np.zeros((plane.height, plane.line_size // 2), np.uint16)
                    buf[:, : a.shape[1]] = a
                    plane.update(buf.tobytes())
            else:
                f = av.VideoFrame.from_ndarray(img, format="bgr24")
            f.pts = i
            for p in s.encode(f):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return path


def _set_display_matrix(path: Path, a: int, b: int, c: int, d: int) -> None:
    """Write the track header's display matrix (what a phone writes for portrait video) in place."""
    data = bytearray(path.read_bytes())
    k = data.find(b"tkhd")
    version = data[k + 4]
    off = k + 8 + (20 if version == 0 else 32) + 16  # fields before the matrix (ISO/IEC 14496-12, 8.3.2)
    data[off : off + 36] = struct.pack(">9i", a << 16, b << 16, 0, c << 16, d << 16, 0, 0, 0, 1 << 30)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(("matrix", "rotation", "marker_at"), [((0, 1, -1, 0), 270, "top-right"), ((-1, 0, 0, -1), 180, "bottom-right")])
def test_video_rotation_metadata_is_applied(tmp_path: Path, matrix: tuple[int, int, int, int], rotation: int, marker_at: str) -> None:
    img = np.zeros((48, 64, 3), np.uint8)
    img[:12, :16] = 255  # stored top-left
    clip = _write_clip(tmp_path / "portrait.mp4", [img] * 4)
    _set_display_matrix(clip, *matrix)
    info = probe(clip)
    assert info.rotation == rotation
    assert (info.width, info.height) == ((48, 64) if rotation in (90, 270) else (64, 48))
    frames = list(iter_frames(clip))
    shown = frames[0].image[..., 0] > 128
    assert shown.shape == (info.height, info.width)
    rows, cols = np.nonzero(shown)
    h, w = shown.shape
    where = f"{'top' if rows.mean() < h / 2 else 'bottom'}-{'left' if cols.mean() < w / 2 else 'right'}"
    assert where == marker_at


def _pq_signal(nits: np.ndarray) -> np.ndarray:
    """SMPTE ST 2084 inverse EOTF: nits -> signal in [0, 1]."""
    m1, m2, c1, c2, c3 = 2610 / 16384, 2523 / 4096 * 128, 3424 / 4096, 2413 / 4096 * 32, 2392 / 4096 * 32
    y = (np.asarray(nits, dtype=np.float64) / 10000.0) ** m1
    return ((c1 + c2 * y) / (1 + c3 * y)) ** m2


NITS = [0.5, 10.0, 100.0, 203.0, 500.0, 1000.0]


def test_hdr10_hevc_main10_is_tone_mapped_to_8_bit(tmp_path: Path) -> None:
    """A 10-bit PQ clip of grey patches from 0.5 to 1000 nits: diffuse white (203 nits) near 191,
    the highlights above it keep their gradation up to the 1000-nit peak (255), nothing clips."""
    if "libx265" not in av.codecs_available:
        pytest.skip("this FFmpeg has no HEVC encoder")
    w, h = 32 * len(NITS), 64
    y = np.zeros((h, w), np.uint16)
    for k, n in enumerate(NITS):
        y[:, 32 * k : 32 * (k + 1)] = round(64 + 876 * float(_pq_signal(n)))  # 10-bit limited range
    chroma = np.full((h // 2, w), 512, np.uint16)  # the Cb and Cr planes (each h/2 x w/2), neutral grey
    clip = _write_clip(tmp_path / "hdr10.mp4", [np.vstack([y, chroma])] * 3, codec="libx265", pix_fmt="yuv420p10le",
                       options={"x265-params": "log-level=error:colorprim=bt2020:transfer=smpte2084:colormatrix=bt2020nc"})
    assert probe(clip).codec == "hevc"
    frames = list(iter_frames(clip))
    img = frames[0].image
    assert img.dtype == np.uint8 and img.shape == (h, w, 3)
    levels = [int(img[h // 2, 32 * k + 16, 1]) for k in range(len(NITS))]
    assert abs(levels[3] - 191) <= 3, levels  # diffuse white
    assert levels[-1] >= 250, levels  # the peak
    assert all(b - a >= 15 for a, b in zip(levels, levels[1:], strict=False)), levels  # highlights distinct, no clipping
    grey = next(iter_frames(clip, grey=True, max_size=96)).image
    assert grey.ndim == 2 and grey.shape == (32, 96)


def test_tone_map_hdr_hlg_reference_white_and_shape_check() -> None:
    """HLG's 75% signal is diffuse white (BT.2408): it lands where PQ's 203 nits does."""
    hlg = np.full((2, 2, 3), round(0.75 * 65535), np.uint16)
    pq = np.full((2, 2, 3), round(float(_pq_signal(203.0)) * 65535), np.uint16)
    assert abs(int(tone_map_hdr(hlg, "hlg")[0, 0, 0]) - int(tone_map_hdr(pq, "pq")[0, 0, 0])) <= 2
    with pytest.raises(InputError, match=r"tone_map_hdr expects \(H, W, 3\) uint16"):
        tone_map_hdr(np.zeros((2, 2), np.uint16), "pq")


def test_staging_tolerates_a_folder_without_links(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where links are impossible (Windows without developer mode) the upright image is still linked-or-copied."""
    photos = tmp_path / "photos"
    photos.mkdir()
    save_rotated_jpeg(photos / "a.jpg", smooth_texture(13), 1)
    save_rotated_jpeg(photos / "b.jpg", smooth_texture(14), 3)

    def no_links(self: Path, target: str | os.PathLike[str], target_is_directory: bool = False) -> None:
        raise OSError("symlinks not permitted")

    monkeypatch.setattr(Path, "symlink_to", no_links)
    ws = Workspace(tmp_path / "ws")
    assert stage_images(photos, ws) == ["a.jpg", "b.png"]
    assert not (ws.images_dir / "a.jpg").is_symlink() and (ws.images_dir / "a.jpg").stat().st_size == (photos / "a.jpg").stat().st_size


# ---------------------------------------------------------------------------------- registration
@pytest.mark.slow
def test_rotated_and_heic_photos_register_like_their_upright_twins(demo_sparse: Path, tmp_path: Path) -> None:
    """A synthetic 4-phone capture as phones write it (two photos stored sideways with EXIF 6 and 8,
    one HEIC) registers with the same poses as its twins: the same photos decoded and turned upright
    without sfm-face (OpenCV ignoring the tag + numpy; pillow-heif), as plain PNGs. Measured: 0.0000
    deg on every pair on a render of the head without the barn (scripts/check_phone_inputs.py also
    compares with the rendered PNGs: 0.05 deg median, 0.11 max, the codecs' own loss). The capture is now
    the demo's (rendered once for the session by the ``demo_sparse`` fixture): the sample head in its barn
    at 960x540; at 480x270 the 4-phone model is fragile."""
    from sfm_face import sparse
    from sfm_face.config import SparseConfig
    from sfm_face.evaluate.poses import poses_from_reconstruction, relative_rotation_errors_deg

    capture = demo_sparse / "ws" / "capture"
    phone, twins = tmp_path / "phone", tmp_path / "twins"
    phone.mkdir()
    twins.mkdir()
    for k, src in enumerate(sorted((capture / "images").glob("*.png"))):
        rgb = np.asarray(Image.open(src).convert("RGB"))
        if k == 0:
            Image.fromarray(rgb).save(phone / src.name)
        elif k in (1, 2):
            save_rotated_jpeg(phone / f"{src.stem}.jpg", rgb, 6 if k == 1 else 8, camera=False)  # one camera, like the twins
        else:
            Image.fromarray(rgb).save(phone / f"{src.stem}.heic", quality=90)
    for src in sorted(phone.iterdir()):
        if src.suffix == ".heic":
            bgr = np.asarray(pillow_heif.open_heif(src).to_pillow().convert("RGB"))[..., ::-1]
        else:
            bgr = cv2.imread(str(src), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
            turns = {1: 0, 6: -1, 8: 1}[Image.open(src).getexif().get(0x0112, 1)]
            bgr = np.rot90(bgr, turns)
        cv2.imwrite(str(twins / f"{src.stem}.png"), np.ascontiguousarray(bgr))
    poses = {}
    for label, folder in (("phone", phone), ("twins", twins)):
        ws = Workspace(tmp_path / f"ws_{label}")
        sparse.run(folder, ws, SparseConfig())
        poses[label] = poses_from_reconstruction(ws.read_sparse_model())
    assert sorted(poses["phone"]) == sorted(poses["twins"]) == ["phone1.png", "phone2.png", "phone3.png", "phone4.png"]
    rel = relative_rotation_errors_deg(poses["phone"], poses["twins"], exact_names=True)
    assert len(rel) == 6 and rel.max() < 0.1, rel
