"""A ROS 2 node that localises the vehicle with objloc (rclpy + the objloc package).

Subscribes to a labelled point cloud (sensor_msgs/PointCloud2 with x, y, z
and a SemanticKITTI label field), the GNSS fix (sensor_msgs/NavSatFix) and
the odometry (nav_msgs/Odometry); per scan it extracts the objects, adds them
to a 30 m local map with the odometry's pose, sends that to the objloc
server with the latest fix, and publishes each localised answer as
geometry_msgs/PoseWithCovarianceStamped in the ENU frame `objloc_map`
(origin: the first fix, as a latched `objloc_origin` parameter; x east, y
north, z up). Refusals are logged with the server's reason and publish
nothing — a filter (robot_localization's EKF, `pose0`) treats them as no
measurement.

    ros2 run --prefix 'python3' ... or: python3 ros2_node.py --ros-args -p server:=http://127.0.0.1:50051

UNTESTED HERE: ROS 2 is not installable on objloc's CI machines (no ROS
apt repository). Everything it calls — objloc.extract, objloc.LocalMap,
objloc.Client — is tested in python/tests against real servers, and
`objloc replay` runs the same loop on MCAP bags without ROS.
"""

import math

import numpy as np
import objloc
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import NavSatFix, PointCloud2
from sensor_msgs_py import point_cloud2


def matrix_of(pose) -> np.ndarray:
    """geometry_msgs/Pose as a 4×4 matrix."""
    q, p = pose.orientation, pose.position
    x, y, z, w = q.x, q.y, q.z, q.w
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, (p.x, p.y, p.z)
    return m


def quaternion_of(r: np.ndarray):
    """(x, y, z, w) of a rotation matrix (Shepperd's method, w branch; objloc's poses are near level)."""
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    w4 = 4.0 * w if w > 1e-9 else 1e-9
    return ((r[2, 1] - r[1, 2]) / w4, (r[0, 2] - r[2, 0]) / w4, (r[1, 0] - r[0, 1]) / w4, w)


class ObjlocNode(Node):
    def __init__(self):
        super().__init__("objloc")
        server = self.declare_parameter("server", "http://127.0.0.1:50051").value
        self.label_field = self.declare_parameter("label_field", "label").value
        window_m = self.declare_parameter("window_m", 30.0).value
        self.client = objloc.Client(server, timeout_s=0.2)
        self.local_map = objloc.LocalMap(window_m=window_m, odometry_sigma_pct=1.0)
        self.fix, self.odom, self.origin = None, None, None
        self.create_subscription(NavSatFix, "gps/fix", self.on_fix, 10)
        self.create_subscription(Odometry, "odom", self.on_odom, 50)
        self.create_subscription(PointCloud2, "points_labelled", self.on_scan, 2)
        self.pub = self.create_publisher(PoseWithCovarianceStamped, "objloc/pose", 10)

    def on_fix(self, msg: NavSatFix):
        if msg.status.status >= 0:
            self.fix = msg
            self.origin = self.origin or (msg.latitude, msg.longitude)

    def on_odom(self, msg: Odometry):
        self.odom = matrix_of(msg.pose.pose)

    def on_scan(self, msg: PointCloud2):
        if self.fix is None or self.odom is None:
            return
        rows = point_cloud2.read_points_numpy(msg, field_names=("x", "y", "z", self.label_field))
        points = np.zeros((len(rows), 4), dtype=np.float32)
        points[:, :3] = rows[:, :3]
        objects = objloc.extract(points, rows[:, 3].astype(np.uint32))
        self.local_map.add(objects, self.odom)
        accuracy = math.sqrt(max(self.fix.position_covariance[0], self.fix.position_covariance[4])) or None
        try:
            a = self.client.localize(self.local_map, self.fix.latitude, self.fix.longitude, accuracy_m=accuracy)
        except objloc.ObjlocError as e:
            self.get_logger().warn(f"objloc: {e}")
            return
        if not a.localised:
            self.get_logger().info(f"not localised ({a.reason_code}): {a.reason}")
            return
        east, north = objloc.to_enu(self.origin, a.lat, a.lon)
        out = PoseWithCovarianceStamped()
        out.header.stamp, out.header.frame_id = msg.header.stamp, "objloc_map"
        out.pose.pose.position.x, out.pose.pose.position.y = east, north
        out.pose.pose.position.z = float(a.t_tile_from_vehicle[2, 3])
        x, y, z, w = quaternion_of(a.t_tile_from_vehicle[:3, :3])
        out.pose.pose.orientation.x, out.pose.pose.orientation.y = x, y
        out.pose.pose.orientation.z, out.pose.pose.orientation.w = z, w
        if a.covariance is not None:
            out.pose.covariance = [float(v) for v in a.covariance.reshape(36)]
        self.pub.publish(out)


def main():
    rclpy.init()
    rclpy.spin(ObjlocNode())


if __name__ == "__main__":
    main()
