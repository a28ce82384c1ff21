//! The ROS 2 messages objloc's bags carry, as serde types for CDR (the
//! `cdr` crate: little-endian encapsulation, alignment from the payload's
//! start, as rmw writes them), with their `ros2msg` definitions for the
//! MCAP schema records — the text rosbag2 stores, each dependency after a
//! line of `=` and `MSG: package/Type`, which readers without ROS
//! (mcap-ros2-support, Foxglove) decode with.

use serde::de::{SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// The stamp of `ns` nanoseconds since the epoch.
    pub fn from_ns(ns: u64) -> Time {
        Time { sec: (ns / 1_000_000_000) as i32, nanosec: (ns % 1_000_000_000) as u32 }
    }
    /// Nanoseconds since the epoch (a stamp before it counts as 0).
    pub fn ns(self) -> u64 {
        u64::try_from(self.sec).unwrap_or(0) * 1_000_000_000 + u64::from(self.nanosec)
    }
}

/// A ROS `string`: written as CDR writes strings (length with the NUL, the
/// bytes, the NUL); read as the `uint8` sequence it is on the wire, element
/// by element, so a length that lies about the message fails at the message's
/// end instead of allocating what it claims (the `cdr` crate's own string
/// reader allocates the claimed length first).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RosString(pub String);

impl From<&str> for RosString {
    fn from(s: &str) -> RosString {
        RosString(s.to_string())
    }
}

impl Serialize for RosString {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.0)
    }
}

impl<'de> Deserialize<'de> for RosString {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<RosString, D::Error> {
        let mut bytes = Vec::<u8>::deserialize(d)?;
        if bytes.last() == Some(&0) {
            bytes.pop();
        }
        String::from_utf8(bytes).map(RosString).map_err(|_| serde::de::Error::custom("a string that is not UTF-8"))
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: RosString,
}

/// A `uint8[]`: written in one piece; read element by element, so a length
/// that lies about the message cannot make the reader allocate it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Bytes(pub Vec<u8>);

impl Serialize for Bytes {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(&self.0)
    }
}

impl<'de> Deserialize<'de> for Bytes {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Bytes, D::Error> {
        Ok(Bytes(Vec::<u8>::deserialize(d)?))
    }
}

/// A `float64[N]` (fixed arrays have no length on the wire; serde derives
/// arrays up to 32 only, covariances are 36).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fixed<const N: usize>(pub [f64; N]);

impl<const N: usize> Default for Fixed<N> {
    fn default() -> Self {
        Fixed([0.0; N])
    }
}

impl<const N: usize> Serialize for Fixed<N> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(N)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de, const N: usize> Deserialize<'de> for Fixed<N> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Fixed<N>, D::Error> {
        struct V<const N: usize>;
        impl<'de, const N: usize> Visitor<'de> for V<N> {
            type Value = Fixed<N>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "{N} float64")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Fixed<N>, A::Error> {
                let mut out = [0.0; N];
                for (i, v) in out.iter_mut().enumerate() {
                    *v = seq.next_element()?.ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Fixed(out))
            }
        }
        d.deserialize_tuple(N, V::<N>)
    }
}

/// `sensor_msgs/PointField`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: RosString,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// PointField datatypes.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;
}

/// `sensor_msgs/PointCloud2`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: Bytes,
    pub is_dense: bool,
}

/// `sensor_msgs/NavSatStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NavSatStatus {
    pub status: i8,
    pub service: u16,
}

/// `sensor_msgs/NavSatFix`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NavSatFix {
    pub header: Header,
    pub status: NavSatStatus,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    pub position_covariance: Fixed<9>,
    pub position_covariance_type: u8,
}

/// NavSatFix covariance types.
pub const COVARIANCE_TYPE_UNKNOWN: u8 = 0;
/// Only the diagonal is known.
pub const COVARIANCE_TYPE_DIAGONAL_KNOWN: u8 = 2;

/// `geometry_msgs/Point` (also `Vector3`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

impl Pose {
    /// The ROS form of a rigid transform.
    pub fn from_isometry(t: &objloc_core::Pose) -> Pose {
        let p = t.translation.vector;
        let q = t.rotation.quaternion();
        Pose { position: Point { x: p.x, y: p.y, z: p.z }, orientation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w } }
    }

    /// The rigid transform (the quaternion normalised; a zero one is an error).
    pub fn to_isometry(self) -> Result<objloc_core::Pose, String> {
        let o = self.orientation;
        let q = nalgebra::Quaternion::new(o.w, o.x, o.y, o.z);
        let n = q.norm();
        let finite = [self.position.x, self.position.y, self.position.z].iter().all(|v| v.is_finite());
        if !(n.is_finite() && n > 1e-6 && finite) {
            return Err(format!("pose {self:?} is not a rigid transform"));
        }
        Ok(nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(self.position.x, self.position.y, self.position.z),
            nalgebra::UnitQuaternion::from_quaternion(q),
        ))
    }
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Fixed<36>,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Point,
    pub angular: Point,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Fixed<36>,
}

/// `nav_msgs/Odometry`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: RosString,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `geometry_msgs/PoseWithCovarianceStamped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovarianceStamped {
    pub header: Header,
    pub pose: PoseWithCovariance,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// Encodes a message as rmw does (CDR, little-endian encapsulation).
pub fn to_cdr<T: Serialize>(msg: &T) -> Result<Vec<u8>, cdr::Error> {
    cdr::serialize::<_, _, cdr::CdrLe>(msg, cdr::Infinite)
}

/// Decodes a CDR message (either byte order, read from its encapsulation),
/// reading no more than the message holds.
pub fn from_cdr<'de, T: Deserialize<'de>>(data: &[u8]) -> Result<T, cdr::Error> {
    cdr::deserialize_from(data, cdr::Bounded(data.len() as u64))
}

// The definitions, as in the ROS 2 (Humble…Jazzy) interface packages, comments left out.
const TIME: &str = "int32 sec\nuint32 nanosec\n";
const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const POINT_FIELD: &str = "uint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\nuint8 INT32   = 5\nuint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8  datatype\nuint32 count\n";
const POINT_CLOUD2: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool    is_bigendian\nuint32  point_step\nuint32  row_step\nuint8[] data\nbool is_dense\n";
const NAV_SAT_STATUS: &str = "int8 STATUS_NO_FIX =  -1\nint8 STATUS_FIX =      0\nint8 STATUS_SBAS_FIX = 1\nint8 STATUS_GBAS_FIX = 2\nint8 status\nuint16 SERVICE_GPS =     1\nuint16 SERVICE_GLONASS = 2\nuint16 SERVICE_COMPASS = 4\nuint16 SERVICE_GALILEO = 8\nuint16 service\n";
const NAV_SAT_FIX: &str = "std_msgs/Header header\nNavSatStatus status\nfloat64 latitude\nfloat64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\nuint8 COVARIANCE_TYPE_UNKNOWN = 0\nuint8 COVARIANCE_TYPE_APPROXIMATED = 1\nuint8 COVARIANCE_TYPE_DIAGONAL_KNOWN = 2\nuint8 COVARIANCE_TYPE_KNOWN = 3\nuint8 position_covariance_type\n";
const POINT: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
const POSE: &str = "Point position\nQuaternion orientation\n";
const POSE_WITH_COVARIANCE: &str = "Pose pose\nfloat64[36] covariance\n";
const TWIST: &str = "Vector3  linear\nVector3  angular\n";
const TWIST_WITH_COVARIANCE: &str = "Twist twist\nfloat64[36] covariance\n";
const ODOMETRY: &str = "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n";
const POSE_WITH_COVARIANCE_STAMPED: &str = "std_msgs/Header header\nPoseWithCovariance pose\n";
const POSE_STAMPED: &str = "std_msgs/Header header\nPose pose\n";

/// A message definition: the name a dependency line gives it, its text,
/// and the definitions its fields use.
struct Def {
    name: &'static str,
    text: &'static str,
    uses: &'static [&'static Def],
}

static TIME_DEF: Def = Def { name: "builtin_interfaces/Time", text: TIME, uses: &[] };
static HEADER_DEF: Def = Def { name: "std_msgs/Header", text: HEADER, uses: &[&TIME_DEF] };
static POINT_FIELD_DEF: Def = Def { name: "sensor_msgs/PointField", text: POINT_FIELD, uses: &[] };
static NAV_SAT_STATUS_DEF: Def = Def { name: "sensor_msgs/NavSatStatus", text: NAV_SAT_STATUS, uses: &[] };
static POINT_DEF: Def = Def { name: "geometry_msgs/Point", text: POINT, uses: &[] };
static VECTOR3_DEF: Def = Def { name: "geometry_msgs/Vector3", text: POINT, uses: &[] };
static QUATERNION_DEF: Def = Def { name: "geometry_msgs/Quaternion", text: QUATERNION, uses: &[] };
static POSE_DEF: Def = Def { name: "geometry_msgs/Pose", text: POSE, uses: &[&POINT_DEF, &QUATERNION_DEF] };
static POSE_WITH_COVARIANCE_DEF: Def =
    Def { name: "geometry_msgs/PoseWithCovariance", text: POSE_WITH_COVARIANCE, uses: &[&POSE_DEF] };
static TWIST_DEF: Def = Def { name: "geometry_msgs/Twist", text: TWIST, uses: &[&VECTOR3_DEF] };
static TWIST_WITH_COVARIANCE_DEF: Def =
    Def { name: "geometry_msgs/TwistWithCovariance", text: TWIST_WITH_COVARIANCE, uses: &[&TWIST_DEF] };

/// A message type's schema: its ROS name and its `ros2msg` text with every
/// definition it uses, directly or not, appended once each.
pub struct Schema {
    /// e.g. `sensor_msgs/msg/PointCloud2`.
    pub name: &'static str,
    own: &'static str,
    uses: &'static [&'static Def],
}

impl Schema {
    /// The schema record's data (dependencies depth first, as rosbag2 lists them).
    pub fn text(&self) -> String {
        fn append(uses: &[&'static Def], seen: &mut Vec<&'static str>, s: &mut String) {
            for d in uses {
                if seen.contains(&d.name) {
                    continue;
                }
                seen.push(d.name);
                s.push_str(&"=".repeat(80));
                s.push_str("\nMSG: ");
                s.push_str(d.name);
                s.push('\n');
                s.push_str(d.text);
                append(d.uses, seen, s);
            }
        }
        let mut s = self.own.to_string();
        append(self.uses, &mut Vec::new(), &mut s);
        s
    }
}

pub const POINT_CLOUD2_SCHEMA: Schema =
    Schema { name: "sensor_msgs/msg/PointCloud2", own: POINT_CLOUD2, uses: &[&HEADER_DEF, &POINT_FIELD_DEF] };
pub const NAV_SAT_FIX_SCHEMA: Schema =
    Schema { name: "sensor_msgs/msg/NavSatFix", own: NAV_SAT_FIX, uses: &[&HEADER_DEF, &NAV_SAT_STATUS_DEF] };
pub const ODOMETRY_SCHEMA: Schema = Schema {
    name: "nav_msgs/msg/Odometry",
    own: ODOMETRY,
    uses: &[&HEADER_DEF, &POSE_WITH_COVARIANCE_DEF, &TWIST_WITH_COVARIANCE_DEF],
};
pub const POSE_WITH_COVARIANCE_STAMPED_SCHEMA: Schema = Schema {
    name: "geometry_msgs/msg/PoseWithCovarianceStamped",
    own: POSE_WITH_COVARIANCE_STAMPED,
    uses: &[&HEADER_DEF, &POSE_WITH_COVARIANCE_DEF],
};
pub const POSE_STAMPED_SCHEMA: Schema =
    Schema { name: "geometry_msgs/msg/PoseStamped", own: POSE_STAMPED, uses: &[&HEADER_DEF, &POSE_DEF] };

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip_through_cdr_with_the_little_endian_header() {
        let fix = NavSatFix {
            header: Header { stamp: Time { sec: 5, nanosec: 7 }, frame_id: "gps".into() },
            status: NavSatStatus { status: 0, service: 1 },
            latitude: 49.0,
            longitude: 8.4,
            altitude: 110.0,
            position_covariance: Fixed([9.0, 0.0, 0.0, 0.0, 9.0, 0.0, 0.0, 0.0, 36.0]),
            position_covariance_type: COVARIANCE_TYPE_DIAGONAL_KNOWN,
        };
        let bytes = to_cdr(&fix).expect("encodes");
        assert_eq!(&bytes[..4], &[0, 1, 0, 0], "CDR little-endian encapsulation");
        // header: sec 4 + nanosec 4 + string (4 + "gps\0") = 16; status i8 at 16, u16 aligned to 18; f64 at 24.
        assert_eq!(f64::from_le_bytes(bytes[4 + 24..4 + 32].try_into().expect("8 bytes")), 49.0);
        assert_eq!(from_cdr::<NavSatFix>(&bytes).expect("decodes"), fix);
        let cloud = PointCloud2 {
            header: Header::default(),
            height: 1,
            width: 2,
            fields: vec![PointField { name: "x".into(), offset: 0, datatype: datatype::FLOAT32, count: 1 }],
            is_bigendian: false,
            point_step: 4,
            row_step: 8,
            data: Bytes(vec![1, 2, 3, 4, 5, 6, 7, 8]),
            is_dense: true,
        };
        assert_eq!(from_cdr::<PointCloud2>(&to_cdr(&cloud).expect("encodes")).expect("decodes"), cloud);
    }

    #[test]
    fn a_truncated_message_is_an_error_not_a_panic() {
        let bytes = to_cdr(&PoseStamped {
            header: Header::default(),
            pose: Pose::from_isometry(&objloc_core::Pose::identity()),
        })
        .expect("encodes");
        for n in 0..bytes.len() {
            assert!(from_cdr::<PoseStamped>(&bytes[..n]).is_err(), "{n} bytes decoded");
        }
    }

    #[test]
    fn a_length_that_lies_is_an_error_at_the_messages_end() {
        let mut bytes = to_cdr(&Header { stamp: Time::default(), frame_id: "velodyne".into() }).expect("encodes");
        // The frame_id's length (after the 4-byte encapsulation and the 8-byte stamp): 4 GiB claimed.
        bytes[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(from_cdr::<Header>(&bytes).is_err());
        let back = from_cdr::<Header>(
            &to_cdr(&Header { stamp: Time::default(), frame_id: "velodyne".into() }).expect("encodes"),
        );
        assert_eq!(back.expect("decodes").frame_id.0, "velodyne");
    }

    #[test]
    fn schemas_name_every_dependency_once() {
        let t = ODOMETRY_SCHEMA.text();
        assert!(t.starts_with("std_msgs/Header header\n"));
        assert_eq!(t.matches("MSG: geometry_msgs/Pose\n").count(), 1);
        assert!(t.contains("MSG: geometry_msgs/Vector3\nfloat64 x"));
    }
}
