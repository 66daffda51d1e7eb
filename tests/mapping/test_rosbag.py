"""Robot logs: a ROS 1 bag and a ROS 2 MCAP bag written here, imported as TUM folders and read
back: the same images, depth in metres, intrinsics and the camera's poses through tf/odometry."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from mapping.errors import InputError
from mapping.geometry import make_T
from mapping.rosbag import import_bag
from mapping.tum import read_tum

W, H, FRAMES = 32, 24, 4
K = (30.0, 0.0, 15.5, 0.0, 31.0, 11.5, 0.0, 0.0, 1.0)
T_BASE_CAM = make_T(Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix(),
                    [0.1, 0.0, 0.5])  # fmt: skip


def _T_odom_base(i: int) -> np.ndarray:  # noqa: N802
    return make_T(Rotation.from_euler("z", 10.0 * i, degrees=True).as_matrix(), [0.2 * i, 0, 0])


def _frames():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (FRAMES, H, W, 3), dtype=np.uint8)
    depth_mm = rng.integers(300, 5000, (FRAMES, H, W)).astype(np.uint16)
    depth_mm[:, 0, 0] = 0  # no return
    return rgb, depth_mm


class Messages:
    """Messages of one typestore, ROS 1's or ROS 2's names and fields alike."""

    def __init__(self, store: Stores):
        self.ts = get_typestore(store)
        self.ros1 = store == Stores.ROS1_NOETIC

    def new(self, name: str, **fields):
        return self.ts.types[name](**fields)

    def header(self, t: float, frame: str):
        stamp = self.new("builtin_interfaces/msg/Time", sec=int(t), nanosec=int(round(t % 1 * 1e9)))
        extra = {"seq": 0} if self.ros1 else {}
        return self.new("std_msgs/msg/Header", stamp=stamp, frame_id=frame, **extra)

    def image(self, t: float, array: np.ndarray, encoding: str):
        data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        return self.new("sensor_msgs/msg/Image", header=self.header(t, "camera_optical"),
                        height=array.shape[0], width=array.shape[1], encoding=encoding,
                        is_bigendian=0, step=array.shape[1] * array.itemsize *
                        (array.shape[2] if array.ndim == 3 else 1), data=data)  # fmt: skip

    def camera_info(self, t: float):
        roi = self.new("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0,
                       width=0, do_rectify=False)  # fmt: skip
        mats = {"d": np.zeros(5), "k": np.array(K), "r": np.eye(3).ravel(),
                "p": np.zeros(12)}  # fmt: skip
        mats = {(k.upper() if self.ros1 else k): v for k, v in mats.items()}
        return self.new("sensor_msgs/msg/CameraInfo", header=self.header(t, "camera_optical"),
                        height=H, width=W, distortion_model="plumb_bob", binning_x=0,
                        binning_y=0, roi=roi, **mats)  # fmt: skip

    def pose_parts(self, T: np.ndarray):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        xyz = dict(zip("xyz", map(float, T[:3, 3])))
        quat = self.new("geometry_msgs/msg/Quaternion", **dict(zip("xyzw", map(float, q))))
        return xyz, quat

    def odometry(self, t: float, T: np.ndarray):
        xyz, quat = self.pose_parts(T)
        pose = self.new(
            "geometry_msgs/msg/Pose",
            position=self.new("geometry_msgs/msg/Point", **xyz),
            orientation=quat,
        )
        zero3 = self.new("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        twist = self.new("geometry_msgs/msg/Twist", linear=zero3, angular=zero3)
        return self.new("nav_msgs/msg/Odometry", header=self.header(t, "odom"),
                        child_frame_id="base_link",
                        pose=self.new("geometry_msgs/msg/PoseWithCovariance", pose=pose,
                                      covariance=np.zeros(36)),
                        twist=self.new("geometry_msgs/msg/TwistWithCovariance", twist=twist,
                                       covariance=np.zeros(36)))  # fmt: skip

    def tf(self, t: float, parent: str, child: str, T: np.ndarray):
        xyz, quat = self.pose_parts(T)
        transform = self.new("geometry_msgs/msg/Transform",
                             translation=self.new("geometry_msgs/msg/Vector3", **xyz),
                             rotation=quat)  # fmt: skip
        stamped = self.new("geometry_msgs/msg/TransformStamped", header=self.header(t, parent),
                           child_frame_id=child, transform=transform)  # fmt: skip
        return self.new("tf2_msgs/msg/TFMessage", transforms=[stamped])


def _messages(m: Messages, depth_encoding: str):
    """(topic, type, time, message) of the log, in time order."""
    rgb, depth_mm = _frames()
    yield "/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", 1.0, m.camera_info(1.0)
    if not m.ros1:
        yield (
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            1.0,
            m.tf(1.0, "base_link", "camera_optical", T_BASE_CAM),
        )
    for i in range(FRAMES):
        t = 10.0 + 0.1 * i
        if m.ros1:
            # ROS 1 here: odometry gives base_link; the camera sits on it at T_BASE_CAM, which
            # this log does not tell, so its poses are the camera frame's only with the tf.
            yield "/odom", "nav_msgs/msg/Odometry", t, m.odometry(t, _T_odom_base(i))
        else:
            yield "/tf", "tf2_msgs/msg/TFMessage", t, m.tf(t, "odom", "base_link", _T_odom_base(i))
        yield "/camera/color/image_raw", "sensor_msgs/msg/Image", t, m.image(t, rgb[i], "rgb8")
        depth = depth_mm[i] if depth_encoding == "16UC1" else depth_mm[i].astype("f4") / 1000
        yield ("/camera/aligned_depth/image_raw", "sensor_msgs/msg/Image", t + 0.005,
               m.image(t + 0.005, depth, depth_encoding))  # fmt: skip


def _write_ros1(path, m: Messages):
    from rosbags.rosbag1 import Writer

    with Writer(path) as writer:
        connections = {}
        for topic, kind, t, msg in _messages(m, "16UC1"):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, kind, typestore=m.ts)
            writer.write(connections[topic], int(t * 1e9), m.ts.serialize_ros1(msg, kind))


def _write_ros2_mcap(path, m: Messages):
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for topic, kind, t, msg in _messages(m, "32FC1"):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, kind, typestore=m.ts)
            writer.write(connections[topic], int(t * 1e9), m.ts.serialize_cdr(msg, kind))


def _read_back(folder):
    seq = read_tum(folder)
    rgb, depth_mm = _frames()
    assert len(seq) == FRAMES
    k = seq.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (30.0, 31.0, 15.5, 11.5, W, H)
    for i in range(FRAMES):
        frame = seq.frame(i)
        assert np.array_equal(frame.rgb, rgb[i])
        np.testing.assert_allclose(frame.depth_m, depth_mm[i] / 1000.0, atol=1e-6)
    return seq


def test_a_ros1_bag_imports_with_odometry_poses(tmp_path):
    bag = tmp_path / "log.bag"
    _write_ros1(bag, Messages(Stores.ROS1_NOETIC))
    before = bag.read_bytes()
    result = import_bag(bag, tmp_path / "seq")
    assert result.topics.rgb == "/camera/color/image_raw"
    assert result.topics.depth == "/camera/aligned_depth/image_raw"
    assert (result.rgb_frames, result.depth_frames) == (FRAMES, FRAMES)
    # Odometry reaches base_link, not the camera's frame: no poses, no groundtruth.txt.
    assert result.posed_frames == 0 and not (tmp_path / "seq" / "groundtruth.txt").exists()
    assert not _read_back(tmp_path / "seq").has_poses
    assert bag.read_bytes() == before  # the log is only read


def test_a_ros2_mcap_bag_imports_with_poses_through_tf(tmp_path):
    bag = tmp_path / "log2"
    _write_ros2_mcap(bag, Messages(Stores.ROS2_HUMBLE))
    mcap = next(bag.glob("*.mcap"))
    for source in (bag, mcap):  # the bag folder, or its .mcap file alone
        out = tmp_path / f"seq_{source.name}"
        result = import_bag(source, out)
        assert result.posed_frames == FRAMES
        seq = _read_back(out)
        for i in range(FRAMES):
            np.testing.assert_allclose(seq.pose(i), _T_odom_base(i) @ T_BASE_CAM, atol=1e-6)


def test_bad_logs_are_one_clear_error_and_leave_nothing(tmp_path):
    bag = tmp_path / "log.bag"
    _write_ros1(bag, Messages(Stores.ROS1_NOETIC))
    with pytest.raises(InputError, match="no image topic '/nope'"):
        import_bag(bag, tmp_path / "a", rgb_topic="/nope")
    with pytest.raises(InputError, match="not a ROS bag"):
        import_bag(tmp_path, tmp_path / "b")
    broken = tmp_path / "broken.bag"
    broken.write_bytes(bag.read_bytes()[:200])
    with pytest.raises(InputError, match="broken.bag"):
        import_bag(broken, tmp_path / "c")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.bag", "log.bag"]


def test_camera_info_distortion_becomes_the_matching_camera_model(tmp_path):
    from types import SimpleNamespace

    import yaml

    from mapping.rosbag import _intrinsics_yaml

    def info(model, d):
        return SimpleNamespace(k=K, d=d, distortion_model=model, width=W, height=H)

    def read(model, d):
        return yaml.safe_load(_intrinsics_yaml(info(model, d), (H, W), tmp_path / "x.bag"))

    assert read("plumb_bob", [0.0] * 5)["model"] == "PINHOLE"
    assert read("plumb_bob", [0.1, -0.2, 0.001, 0.002, 0.0]) == {
        "fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5, "width": W, "height": H,
        "model": "OPENCV", "depth_factor": 1000.0, "distortion": [0.1, -0.2, 0.001, 0.002],
    }  # fmt: skip
    with_k3 = read("plumb_bob", [0.1, -0.2, 0.001, 0.002, 0.05])
    assert with_k3["model"] == "FULL_OPENCV" and with_k3["distortion"][4] == 0.05
    assert read("equidistant", [0.1, 0.01, 0.0, 0.0])["model"] == "OPENCV_FISHEYE"
    with pytest.raises(InputError, match="distortion model 'weird'"):
        read("weird", [0.1])


def test_an_image_message_shorter_than_its_size_is_a_clear_error(tmp_path):
    from types import SimpleNamespace

    from mapping.rosbag import _colour

    msg = SimpleNamespace(encoding="rgb8", width=W, height=H, step=3 * W, is_bigendian=0,
                          data=np.zeros(3 * W * H - 5, np.uint8))  # fmt: skip
    with pytest.raises(InputError, match="holds 2299 bytes"):
        _colour(msg, tmp_path / "x.bag")


def test_tf_links_are_interpolated_between_their_stamps():
    from mapping.rosbag import TransformTree

    def T_odom_base(t: float) -> np.ndarray:  # noqa: N802
        # constant speed along x and constant yaw rate: exact under linear + spherical
        return make_T(Rotation.from_euler("z", 20.0 * t, degrees=True).as_matrix(),
                      [0.5 * t, 0.0, 0.0])  # fmt: skip

    tree = TransformTree()
    tree.add("/base_link", "camera_optical", 0.0, T_BASE_CAM, static=True)
    stamps = [0.0, 0.1, 0.2, 0.3, 2.0, 2.1]  # a 1.7 s gap after 0.3 s
    for t in stamps[::-1]:  # out of order, as merged topics may be
        tree.add("odom", "base_link", t, T_odom_base(t))
    query = np.array([0.05, 0.27, 1.0, 2.15, 2.5, -0.05])
    got = tree.poses("camera_optical", query)
    for t, T in zip(query[:2], got[:2]):
        np.testing.assert_allclose(T, T_odom_base(t) @ T_BASE_CAM, atol=1e-9)
    assert got[2] is None  # inside the gap: no pose invented
    np.testing.assert_allclose(got[3], T_odom_base(2.1) @ T_BASE_CAM)  # just after the last
    assert got[4] is None  # too far after it
    np.testing.assert_allclose(got[5], T_odom_base(0.0) @ T_BASE_CAM)  # just before the first
    assert tree.root("camera_optical") == "odom"
    assert tree.poses("nowhere", query) == [None] * len(query)
