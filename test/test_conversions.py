"""casstereo_ros.conversions: images, camera geometry, disparity, depth and point clouds."""
import cv2
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header

from casstereo_ros.conversions import (InputError, array_to_image, decode_image, depth_from_disparity,
                                       depth_image, disparity_message, image_to_array, point_cloud,
                                       stereo_geometry)

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
HEADER = Header(frame_id="left_optical")


def camera_info(width=7, height=5, fx=100.0, cx=3.0, cy=2.0, tx=0.0):
    info = CameraInfo(width=width, height=height)
    info.k = [fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0]
    info.p = [fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


@pytest.mark.parametrize("encoding, source", [
    ("rgb8", RGB), ("bgr8", RGB[..., ::-1]),
    ("rgba8", np.dstack([RGB, np.full(RGB.shape[:2], 7, np.uint8)])),
    ("bgra8", np.dstack([RGB[..., ::-1], np.full(RGB.shape[:2], 7, np.uint8)])),
])
def test_colour_encodings_decode_to_rgb(encoding, source):
    decoded = decode_image(array_to_image(np.ascontiguousarray(source), encoding, HEADER))
    assert decoded.encoding == encoding
    np.testing.assert_array_equal(decoded.pixels, RGB)


def test_mono_encodings_keep_their_depth():
    mono8 = RGB[..., 0]
    mono16 = RNG.integers(0, 65536, (5, 7), dtype=np.uint16)
    np.testing.assert_array_equal(decode_image(array_to_image(mono8, "mono8", HEADER)).pixels, mono8)
    decoded = decode_image(array_to_image(mono16, "mono16", HEADER))
    assert decoded.pixels.dtype == np.uint16
    np.testing.assert_array_equal(decoded.pixels, mono16)
    np.testing.assert_array_equal(decoded.rgb8()[..., 1], (mono16 >> 8).astype(np.uint8))


def test_row_padding_is_skipped():
    padded = np.zeros((5, 7 * 3 + 11), np.uint8)
    padded[:, :21] = RGB.reshape(5, 21)
    padded[:, 21:] = 255
    msg = Image(height=5, width=7, encoding="rgb8", step=32, data=padded.tobytes())
    np.testing.assert_array_equal(decode_image(msg).pixels, RGB)


def test_big_endian_mono16():
    values = np.array([[1, 256, 65535]], dtype=np.uint16)
    msg = Image(height=1, width=3, encoding="mono16", step=6, is_bigendian=1,
                data=values.astype(">u2").tobytes())
    np.testing.assert_array_equal(image_to_array(msg), values)


@pytest.mark.parametrize("msg, kind", [
    (Image(height=5, width=7, encoding="yuv422", step=14, data=bytes(70)), "encoding"),
    (Image(height=5, width=7, encoding="32FC1", step=28, data=bytes(140)), "encoding"),
    (Image(height=5, width=7, encoding="rgb8", step=21, data=bytes(100)), "malformed"),
    (Image(height=5, width=7, encoding="rgb8", step=20, data=bytes(100)), "malformed"),
    (Image(height=0, width=7, encoding="rgb8", step=21), "too_small"),
    (CompressedImage(format="jpeg", data=b"not an image"), "decode"),
    (CompressedImage(format="16UC1; compressedDepth png", data=b"x"), "encoding"),
])
def test_bad_images_raise_input_error_with_kind(msg, kind):
    with pytest.raises(InputError) as info:
        decode_image(msg, "left image")
    assert info.value.kind == kind
    assert "left image" in str(info.value)


def test_compressed_png_and_jpeg():
    ok, png = cv2.imencode(".png", cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR))
    decoded = decode_image(CompressedImage(format="rgb8; png compressed bgr8", data=png.tobytes()))
    assert decoded.encoding == "rgb8"
    np.testing.assert_array_equal(decoded.pixels, RGB)

    smooth = cv2.resize(RGB, (64, 48), interpolation=cv2.INTER_LINEAR)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    decoded = decode_image(CompressedImage(format="jpeg", data=jpeg.tobytes()))
    assert decoded.encoding == "bgr8" and decoded.pixels.shape == (48, 64, 3)
    assert np.abs(decoded.pixels.astype(int) - smooth).mean() < 3

    mono16 = RNG.integers(0, 65536, (5, 7), dtype=np.uint16)
    ok, png16 = cv2.imencode(".png", mono16)
    decoded = decode_image(CompressedImage(format="png", data=png16.tobytes()))
    assert decoded.encoding == "mono16"
    np.testing.assert_array_equal(decoded.pixels, mono16)


def test_array_to_image_checks_dtype_and_shape():
    msg = array_to_image(np.ones((5, 7), np.float32), "32FC1", HEADER)
    assert (msg.height, msg.width, msg.step, msg.encoding) == (5, 7, 28, "32FC1")
    assert msg.header.frame_id == "left_optical"
    with pytest.raises(ValueError, match="32FC1"):
        array_to_image(np.ones((5, 7), np.float64), "32FC1", HEADER)
    with pytest.raises(ValueError, match="rgb8"):
        array_to_image(np.ones((5, 7), np.uint8), "rgb8", HEADER)


def test_stereo_geometry_baseline_and_offset():
    geometry = stereo_geometry(camera_info(cx=3.5), camera_info(cx=1.5, tx=-100.0 * 0.12))
    assert geometry.baseline == pytest.approx(0.12)
    assert geometry.f == 100.0 and geometry.disparity_offset == pytest.approx(2.0)
    assert (geometry.width, geometry.height) == (7, 5)
    # A left camera away from the origin: the baseline is the difference of the two.
    shifted = stereo_geometry(camera_info(tx=-100.0 * 0.5), camera_info(tx=-100.0 * 0.62))
    assert shifted.baseline == pytest.approx(0.12)


def test_stereo_geometry_rejects_uncalibrated_and_mismatched_info():
    for bad in (camera_info(fx=0.0), CameraInfo(width=7, height=5)):
        with pytest.raises(InputError) as info:
            stereo_geometry(camera_info(), bad)
        assert info.value.kind == "uncalibrated" and "right" in str(info.value)
    with pytest.raises(InputError) as info:
        stereo_geometry(camera_info(), camera_info(width=8))
    assert info.value.kind == "camera_info_mismatch"


def test_depth_from_disparity_and_depth_images():
    disparity = np.array([[10.0, 0.0, -1.0, np.nan, 0.1]], np.float32)
    depth = depth_from_disparity(disparity, 100.0, 0.12)
    assert depth[0, 0] == pytest.approx(1.2)
    assert np.isnan(depth[0, 1:4]).all()
    assert depth[0, 4] == pytest.approx(120.0)

    as_float = depth_image(depth, "32FC1", HEADER)
    np.testing.assert_array_equal(image_to_array(as_float), depth)
    millimetres = image_to_array(depth_image(depth, "16UC1", HEADER))
    assert millimetres.dtype == np.uint16
    assert millimetres.tolist() == [[1200, 0, 0, 0, 0]]  # 120 m does not fit 16 bits: invalid
    with pytest.raises(ValueError, match="depth encoding"):
        depth_image(depth, "mono16", HEADER)


def test_disparity_message_fields():
    geometry = stereo_geometry(camera_info(cx=3.5), camera_info(cx=1.5, tx=-12.0))
    disparity = np.full((5, 7), 4.0, np.float32)
    msg = disparity_message(disparity, geometry, -2.0, 190.0, 0.5, HEADER)
    assert (msg.f, msg.t, msg.min_disparity, msg.max_disparity, msg.delta_d) == pytest.approx(
        (100.0, 0.12, -2.0, 190.0, 0.5))
    assert (msg.valid_window.x_offset, msg.valid_window.y_offset,
            msg.valid_window.width, msg.valid_window.height) == (0, 0, 7, 5)
    assert msg.header.frame_id == msg.image.header.frame_id == "left_optical"
    np.testing.assert_array_equal(image_to_array(msg.image), disparity)


def test_point_cloud_is_organised_with_rgb_and_nan_holes():
    geometry = stereo_geometry(camera_info(cx=3.0, cy=2.0), camera_info(cx=3.0, tx=-12.0))
    depth = np.full((5, 7), 2.0, np.float32)
    depth[1, 1] = np.nan
    cloud = point_cloud(depth, geometry, RGB, HEADER)
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (5, 7, 16, 112)
    assert [(f.name, f.offset) for f in cloud.fields] == [("x", 0), ("y", 4), ("z", 8), ("rgb", 12)]
    assert cloud.is_dense is False
    points = np.frombuffer(bytes(cloud.data), np.float32).reshape(5, 7, 4)
    np.testing.assert_allclose(points[4, 6, :3], [(6 - 3.0) * 2.0 / 100.0, (4 - 2.0) * 2.0 / 100.0, 2.0])
    assert np.isnan(points[1, 1, :3]).all()
    packed = points[..., 3].copy().view(np.uint32)
    r, g, b = RGB[2, 5].astype(np.uint32)
    assert packed[2, 5] == (r << 16) | (g << 8) | b


def test_messages_survive_serialization():
    depth = np.full((5, 7), 2.0, np.float32)
    geometry = stereo_geometry(camera_info(), camera_info(tx=-12.0))
    for msg, kind in ((depth_image(depth, "32FC1", HEADER), Image),
                      (point_cloud(depth, geometry, RGB, HEADER), PointCloud2)):
        back = deserialize_message(serialize_message(msg), kind)
        assert bytes(back.data) == bytes(msg.data)
    image = deserialize_message(serialize_message(array_to_image(RGB, "rgb8", HEADER)), Image)
    np.testing.assert_array_equal(decode_image(image).pixels, RGB)
