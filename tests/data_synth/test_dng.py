"""Round trips of data_synth.dng through the real decoder, rawpy (LibRaw).

What LibRaw 0.22 (rawpy 0.28) gives back for our files, checked here and
written down in docs/dng.md:

* raw_image / raw_image_visible: the mosaic, exactly (uint16, no margins).
* raw_pattern indexes color_desc b"RGBG" (second green = 3).
* other.shutter_speed (rawpy's name; there is no ``shutter``) = the
  ExposureTime rational, as float32; other.iso_speed = ISOSpeedRatings.
* camera_whitebalance = (1/n_R, 1/n_G, 1/n_B, 0) for AsShotNeutral n.
* rgb_xyz_matrix is LibRaw's built-in table entry for Make/Model (zeros for
  our make): ColorMatrix1 is NOT copied into it. ColorMatrix1 shows in
  color_matrix (rgb_cam) and daylight_whitebalance (pre_mul) instead, via
  dcraw's cam_xyz_coeff with the sRGB primaries.
* Truncated files raise rawpy.LibRawIOError (a LibRawFatalError).
"""

from __future__ import annotations

import dataclasses
import io
import itertools
import struct

import numpy as np
import pytest
import rawpy
import tifffile

from data_synth.dng import DngMetadata, encode_dng, write_dng
from data_synth.tiff import read_linear_tiff, write_linear_tiff

PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
WHITE_LEVELS = (4095, 16383, 65535)  # DN, 12-, 14-, 16-bit sensors
CHANNEL = {"R": 0, "G": 1, "B": 2}
COLOR_MATRIX = (0.9, -0.3, -0.1, -0.4, 1.2, 0.2, -0.05, 0.15, 0.6)
AS_SHOT_NEUTRAL = (0.45, 1.0, 0.8)
# Linear sRGB (D65) -> XYZ, the xyz_rgb table LibRaw uses in cam_xyz_coeff.
XYZ_FROM_SRGB = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
FLOAT32_REL = 1e-6  # relative tolerance for values LibRaw keeps in float32
LIBRAW_MIN_SIZE = 22  # px, LibRaw rejects smaller frames


def make_metadata(**changes) -> DngMetadata:
    """A valid metadata record with the given fields changed."""
    base = DngMetadata(
        cfa_pattern="RGGB",
        black_level=256,
        white_level=16383,
        exposure_time_s=1 / 125,
        iso=200,
        color_matrix1=COLOR_MATRIX,
        as_shot_neutral=AS_SHOT_NEUTRAL,
    )
    return dataclasses.replace(base, **changes)


def random_mosaic(shape, white_level, seed=0) -> np.ndarray:
    """Uniform random DN in [0, white_level], both ends included."""
    return np.random.default_rng(seed).integers(0, white_level, shape, dtype=np.uint16, endpoint=True)


def odd_mosaics(white_level):
    """Mosaics with structure a decoder could get wrong (order, extremes, bytes)."""
    height, width = 48, 70
    rows, cols = np.indices((height, width))
    yield "zeros", np.zeros((height, width), np.uint16)
    yield "saturated", np.full((height, width), white_level, np.uint16)
    yield "checker", np.where((rows + cols) % 2 == 0, 0, white_level).astype(np.uint16)
    yield "index", ((rows * width + cols) % (white_level + 1)).astype(np.uint16)
    yield "byte_swapped", np.full((height, width), min(0x0102, white_level), np.uint16)
    yield "column_ramp", (cols * white_level // (width - 1)).astype(np.uint16)


def write_and_read(tmp_path, mosaic, metadata, name="frame.dng"):
    """Write a DNG, open it with rawpy and return what LibRaw reports."""
    path = tmp_path / name
    write_dng(path, mosaic, metadata)
    with rawpy.imread(str(path)) as raw:
        return {
            "raw_image": raw.raw_image.copy(),
            "raw_image_visible": raw.raw_image_visible.copy(),
            "raw_pattern": raw.raw_pattern.copy(),
            "color_desc": raw.color_desc,
            "num_colors": raw.num_colors,
            "black": list(raw.black_level_per_channel),
            "white": raw.white_level,
            "shutter_speed": raw.other.shutter_speed,
            "iso_speed": raw.other.iso_speed,
            "camera_whitebalance": list(raw.camera_whitebalance),
            "daylight_whitebalance": list(raw.daylight_whitebalance),
            "rgb_xyz_matrix": raw.rgb_xyz_matrix.copy(),
            "color_matrix": raw.color_matrix.copy(),
            "flip": raw.sizes.flip,
        }


def decoded_pattern(decoded) -> str:
    """The 2x2 CFA cell, row-major, as letters, from raw_pattern and color_desc."""
    desc = decoded["color_desc"].decode("ascii")
    return "".join(desc[index] for index in decoded["raw_pattern"].ravel())


def ifd_entries(data: bytes, offset: int):
    """(tag, type, count, value-or-offset field) of the IFD at ``offset``, as stored."""
    (count,) = struct.unpack_from("<H", data, offset)
    return [struct.unpack_from("<HHI4s", data, offset + 2 + 12 * i) for i in range(count)]


# --- pixels and CFA ---------------------------------------------------------


@pytest.mark.parametrize(
    ("pattern", "white_level"), list(itertools.product(PATTERNS, WHITE_LEVELS))
)
def test_random_mosaic_round_trips_exactly(tmp_path, pattern, white_level):
    mosaic = random_mosaic((64, 96), white_level, seed=white_level)
    metadata = make_metadata(cfa_pattern=pattern, white_level=white_level, black_level=white_level // 64)
    decoded = write_and_read(tmp_path, mosaic, metadata)
    for key in ("raw_image", "raw_image_visible"):
        assert decoded[key].dtype == np.uint16
        np.testing.assert_array_equal(decoded[key], mosaic)
    assert decoded["num_colors"] == 3
    assert decoded["color_desc"] == b"RGBG"
    assert decoded_pattern(decoded) == pattern
    assert decoded["flip"] == 0
    assert decoded["black"] == [metadata.black_level] * 4
    assert decoded["white"] == white_level


@pytest.mark.parametrize("white_level", WHITE_LEVELS)
def test_structured_mosaics_round_trip_exactly(tmp_path, white_level):
    for name, mosaic in odd_mosaics(white_level):
        decoded = write_and_read(tmp_path, mosaic, make_metadata(white_level=white_level), f"{name}.dng")
        np.testing.assert_array_equal(decoded["raw_image"], mosaic, err_msg=name)
        np.testing.assert_array_equal(decoded["raw_image_visible"], mosaic, err_msg=name)


@pytest.mark.parametrize("shape", [(64, 96), (96, 64), (22, 22), (24, 130), (130, 24)])
def test_non_square_sizes_keep_orientation(tmp_path, shape):
    mosaic = random_mosaic(shape, 16383, seed=shape[0] * shape[1])
    decoded = write_and_read(tmp_path, mosaic, make_metadata(cfa_pattern="GBRG"))
    assert decoded["raw_image"].shape == shape
    np.testing.assert_array_equal(decoded["raw_image"], mosaic)
    assert decoded_pattern(decoded) == "GBRG"


def test_black_level_zero_and_full_16_bit_range(tmp_path):
    mosaic = random_mosaic((32, 32), 65535, seed=7)
    mosaic[0, 0], mosaic[0, 1] = 0, 65535
    decoded = write_and_read(tmp_path, mosaic, make_metadata(black_level=0, white_level=65535))
    np.testing.assert_array_equal(decoded["raw_image"], mosaic)
    assert decoded["black"] == [0, 0, 0, 0]
    assert decoded["white"] == 65535


def test_libraw_rejects_frames_below_22_px(tmp_path):
    small = LIBRAW_MIN_SIZE - 2
    path = tmp_path / "small.dng"
    write_dng(path, np.zeros((small, small), np.uint16), make_metadata())
    with pytest.raises(rawpy.LibRawFileUnsupportedError):
        rawpy.imread(str(path))


# --- exposure and colour metadata --------------------------------------------


@pytest.mark.parametrize(
    ("exposure_time_s", "rational"),
    [(1 / 125, (1, 125)), (1 / 8000, (1, 8000)), (1 / 3, (1, 3)), (0.5, (1, 2)), (30.0, (30, 1)), (2.5e-3, (1, 400))],
)
def test_exposure_time_is_an_exact_rational_and_libraw_reads_it(tmp_path, exposure_time_s, rational):
    metadata = make_metadata(exposure_time_s=exposure_time_s, iso=1600)
    data = encode_dng(random_mosaic((32, 32), 16383), metadata)
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        exif = tif.pages[0].tags["ExifTag"].value
    assert exif["ExposureTime"] == rational
    assert exif["ISOSpeedRatings"] == 1600
    decoded = write_and_read(tmp_path, random_mosaic((32, 32), 16383), metadata)
    assert decoded["shutter_speed"] == pytest.approx(rational[0] / rational[1], rel=FLOAT32_REL)
    assert decoded["iso_speed"] == 1600


@pytest.mark.parametrize("neutral", [(0.45, 1.0, 0.8), (1.0, 0.6, 0.3), (0.5, 0.5, 0.5)])
def test_camera_whitebalance_is_reciprocal_of_as_shot_neutral(tmp_path, neutral):
    decoded = write_and_read(tmp_path, random_mosaic((32, 32), 16383), make_metadata(as_shot_neutral=neutral))
    multipliers = decoded["camera_whitebalance"]
    assert multipliers[:3] == pytest.approx([1 / n for n in neutral], rel=FLOAT32_REL)
    assert multipliers[3] == 0  # LibRaw leaves the second green multiplier unset
    assert multipliers[0] / multipliers[1] == pytest.approx(neutral[1] / neutral[0], rel=FLOAT32_REL)
    assert multipliers[2] / multipliers[1] == pytest.approx(neutral[1] / neutral[2], rel=FLOAT32_REL)


@pytest.mark.parametrize(
    ("matrix", "illuminant"),
    [(COLOR_MATRIX, 21), ((0.7, -0.2, -0.05, -0.3, 1.1, 0.25, -0.02, 0.2, 0.5), 17), ((1, 0, 0, 0, 1, 0, 0, 0, 1), 21)],
)
def test_color_matrix1_reaches_rgb_cam_not_rgb_xyz_matrix(tmp_path, matrix, illuminant):
    metadata = make_metadata(color_matrix1=matrix, calibration_illuminant1=illuminant)
    decoded = write_and_read(tmp_path, random_mosaic((32, 32), 16383), metadata)
    # rgb_xyz_matrix is LibRaw's built-in table entry for Make/Model; there
    # is none for "shadowfit", and the DNG ColorMatrix1 is not copied there.
    np.testing.assert_array_equal(decoded["rgb_xyz_matrix"], np.zeros((4, 3)))
    # dcraw's cam_xyz_coeff: cam_rgb = CM @ xyz_from_srgb, rows scaled to sum
    # to 1 (pre_mul = 1 / row sums), rgb_cam = pinv(cam_rgb).
    cam_rgb = np.reshape(matrix, (3, 3)) @ XYZ_FROM_SRGB
    row_sums = cam_rgb.sum(axis=1)
    rgb_cam = np.linalg.pinv(cam_rgb / row_sums[:, None])
    np.testing.assert_allclose(decoded["color_matrix"][:, :3], rgb_cam, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(decoded["color_matrix"][:, 3], 0)
    np.testing.assert_allclose(decoded["daylight_whitebalance"][:3], 1 / row_sums, rtol=FLOAT32_REL)


# --- full development ------------------------------------------------------


@pytest.mark.parametrize("pattern", PATTERNS)
def test_postprocess_develops_a_neutral_as_grey(tmp_path, pattern):
    metadata = make_metadata(cfa_pattern=pattern)
    signal = 4000  # DN above black in the green channel
    cell = [metadata.black_level + signal * AS_SHOT_NEUTRAL[CHANNEL[c]] for c in pattern]
    mosaic = np.tile(np.reshape(np.round(cell), (2, 2)), (32, 48)).astype(np.uint16)
    path = tmp_path / "neutral.dng"
    write_dng(path, mosaic, metadata)
    with rawpy.imread(str(path)) as raw:
        rgb = raw.postprocess(
            adjust_maximum_thr=0,
            use_camera_wb=True,
            no_auto_bright=True,
            gamma=(1, 1),
            output_bps=16,
            output_color=rawpy.ColorSpace.sRGB,
        )
    assert rgb.shape == (64, 96, 3)
    assert rgb.dtype == np.uint16
    # LibRaw scales green by 65535 / (white - black) and the others by the
    # camera white balance on top; sRGB rows of rgb_cam sum to 1.
    expected = signal * 65535 / (metadata.white_level - metadata.black_level)
    np.testing.assert_allclose(rgb.reshape(-1, 3), expected, rtol=1e-3)


# --- file structure and determinism -------------------------------------------


def test_tags_are_sorted_word_aligned_and_typed():
    data = encode_dng(random_mosaic((64, 96), 16383), make_metadata())
    assert data[:8] == b"II*\x00\x08\x00\x00\x00"
    ifd0 = ifd_entries(data, 8)
    tags = [entry[0] for entry in ifd0]
    assert tags == sorted(tags)
    types = {tag: (field_type, count) for tag, field_type, count, _ in ifd0}
    assert types[33422] == (1, 4)  # CFAPattern BYTE x4
    assert types[50721] == (10, 9)  # ColorMatrix1 SRATIONAL x9
    assert types[50728] == (5, 3)  # AsShotNeutral RATIONAL x3
    assert types[50706] == (1, 4)  # DNGVersion
    (exif_offset,) = struct.unpack("<I", dict((e[0], e[3]) for e in ifd0)[34665])
    exif = ifd_entries(data, exif_offset)
    assert [(tag, field_type, count) for tag, field_type, count, _ in exif] == [(33434, 5, 1), (34855, 3, 1)]
    sizes = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 10: 8}
    for _, field_type, count, field in ifd0 + exif:
        if sizes[field_type] * count > 4:
            assert struct.unpack("<I", field)[0] % 2 == 0
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        page = tif.pages[0]
        assert page.tags["DNGVersion"].value == b"\x01\x04\x00\x00"
        assert page.tags["StripOffsets"].value[0] % 2 == 0
        assert page.tags["StripByteCounts"].value == (64 * 96 * 2,)
        assert page.tags["ActiveArea"].value == (0, 0, 64, 96)
        assert page.tags["DefaultCropSize"].value == (96, 64)


def test_encode_dng_is_deterministic(tmp_path):
    mosaic = random_mosaic((64, 96), 16383)
    first = encode_dng(mosaic, make_metadata())
    second = encode_dng(mosaic.copy(), make_metadata())
    assert first == second
    write_dng(tmp_path / "a.dng", mosaic, make_metadata())
    assert (tmp_path / "a.dng").read_bytes() == first


def test_non_contiguous_mosaic_encodes_like_its_copy():
    mosaic = random_mosaic((64, 192), 16383)[:, ::2]
    assert encode_dng(mosaic, make_metadata()) == encode_dng(np.ascontiguousarray(mosaic), make_metadata())


@pytest.mark.parametrize("shape", [(64, 96), (64, 96, 3)])
def test_linear_tiff_round_trips_and_is_deterministic(tmp_path, shape):
    image = random_mosaic(shape, 65535, seed=3)
    write_linear_tiff(tmp_path / "a.tif", image)
    write_linear_tiff(str(tmp_path / "b.tif"), image)
    assert (tmp_path / "a.tif").read_bytes() == (tmp_path / "b.tif").read_bytes()
    back = read_linear_tiff(tmp_path / "a.tif")
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, image)


@pytest.mark.parametrize(
    "image",
    [np.zeros((8, 8), np.float32), np.zeros((8, 8, 4), np.uint16), np.zeros(8, np.uint16), [[0, 1]]],
    ids=["float32", "four_channels", "one_d", "list"],
)
def test_linear_tiff_rejects_bad_images(tmp_path, image):
    with pytest.raises(ValueError, match="image must be"):
        write_linear_tiff(tmp_path / "bad.tif", image)


# --- bad input -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("mosaic", "match"),
    [
        (np.zeros((64, 96), np.float32), r"mosaic must be 2-D uint16 .* got shape \(64, 96\) float32"),
        (np.zeros((64, 96), np.int32), r"mosaic must be 2-D uint16 .* int32"),
        (np.zeros((3, 5), np.uint16), r"mosaic must be 2-D uint16 .* got shape \(3, 5\) uint16"),
        (np.zeros((64, 95), np.uint16), r"mosaic must be 2-D uint16"),
        (np.zeros(64, np.uint16), r"mosaic must be 2-D uint16"),
        (np.zeros((4, 4, 3), np.uint16), r"mosaic must be 2-D uint16"),
        (np.full((4, 4), 16384, np.uint16), r"mosaic holds 16384 DN, above metadata.white_level 16383 DN"),
        ([[0, 1], [2, 3]], r"mosaic must be a numpy.ndarray"),
    ],
    ids=["float32", "int32", "odd", "odd_width", "one_d", "three_d", "above_white", "list"],
)
def test_bad_mosaic_raises(mosaic, match):
    with pytest.raises(ValueError, match=match):
        encode_dng(mosaic, make_metadata())


BAD_METADATA = [
    ("exposure_time_s", -0.01, r"metadata.exposure_time_s must be > 0 s, got -0.01"),
    ("exposure_time_s", 1e-12, r"metadata.exposure_time_s must be within .* s to fit an Exif RATIONAL, got 1e-12"),
    ("exposure_time_s", 5e9, r"metadata.exposure_time_s must be within"),
    ("exposure_time_s", 0.0, r"metadata.exposure_time_s must be > 0 s"),
    ("exposure_time_s", float("nan"), r"metadata.exposure_time_s must be finite"),
    ("cfa_pattern", "RGBG", r"metadata.cfa_pattern must be one of .* got 'RGBG'"),
    ("white_level", 70000, r"metadata.white_level must be in \[1, 65535\] DN, got 70000"),
    ("black_level", 16383, r"metadata.black_level must be in \[0, 16382\] DN, got 16383"),
    ("black_level", -1, r"metadata.black_level must be in"),
    ("black_level", 1.5, r"metadata.black_level must be an int DN"),
    ("iso", 0, r"metadata.iso must be in \[1, 65535\]"),
    ("color_matrix1", (1.0, 0.0), r"metadata.color_matrix1 must hold 9 numbers, got 2"),
    ("color_matrix1", (float("inf"),) * 9, r"metadata.color_matrix1 must be finite"),
    ("as_shot_neutral", (0.0, 1.0, 1.0), r"metadata.as_shot_neutral entries must be in \(0, 1\], got 0.0"),
    ("as_shot_neutral", (1.5, 1.0, 1.0), r"metadata.as_shot_neutral entries must be in \(0, 1\], got 1.5"),
    ("bits_per_sample", 14, r"metadata.bits_per_sample must be 16 bit, got 14"),
    ("calibration_illuminant1", 99, r"metadata.calibration_illuminant1 must be an Exif LightSource code"),
    ("make", "caméra", r"metadata.make must be a non-empty ASCII string"),
    ("model", "", r"metadata.model must be a non-empty ASCII string"),
]


@pytest.mark.parametrize(
    ("field", "value", "match"),
    BAD_METADATA,
    ids=[f"{field}={value!r}" for field, value, _ in BAD_METADATA],
)
def test_bad_metadata_raises(tmp_path, field, value, match):
    metadata = make_metadata(**{field: value})
    with pytest.raises(ValueError, match=match):
        encode_dng(np.zeros((64, 96), np.uint16), metadata)
    with pytest.raises(ValueError, match=match):
        write_dng(tmp_path / "bad.dng", np.zeros((64, 96), np.uint16), metadata)
    assert not (tmp_path / "bad.dng").exists()


def test_metadata_must_be_dng_metadata():
    with pytest.raises(ValueError, match="metadata must be a DngMetadata, got dict"):
        encode_dng(np.zeros((64, 96), np.uint16), {"cfa_pattern": "RGGB"})


# --- truncated files -----------------------------------------------------------


def test_truncated_pixel_data_raises_libraw_io_error_on_unpack(tmp_path):
    data = encode_dng(random_mosaic((64, 96), 16383), make_metadata())
    path = tmp_path / "half.dng"
    path.write_bytes(data[: len(data) // 2])
    with rawpy.imread(str(path)) as raw:  # the IFDs are intact, so it opens
        with pytest.raises(rawpy.LibRawIOError) as caught:
            raw.raw_image  # noqa: B018 (the property unpacks)
    assert isinstance(caught.value, rawpy.LibRawFatalError)
    assert isinstance(caught.value, rawpy.LibRawError)


@pytest.mark.parametrize("keep", [8, 100])
def test_truncated_ifd_raises_libraw_io_error_on_open(tmp_path, keep):
    data = encode_dng(random_mosaic((64, 96), 16383), make_metadata())
    path = tmp_path / "stub.dng"
    path.write_bytes(data[:keep])
    with pytest.raises(rawpy.LibRawIOError):
        rawpy.imread(str(path))
