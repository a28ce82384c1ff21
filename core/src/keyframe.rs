//! A keyframe as an operator uploads it: an encoded object set and the
//! geo-referenced pose of the LiDAR that saw it. The one record type that the
//! map builder, the client, the demo map and the server's upload share.

/// One keyframe of an upload.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeUpload {
    /// The drive that recorded it (empty: unnamed).
    pub drive: String,
    /// Unique in its drive.
    pub id: u64,
    /// Encoded object set (see [`crate::codec`]).
    pub objects: Vec<u8>,
    /// WGS84 of the LiDAR origin, degrees.
    pub lat: f64,
    /// WGS84 of the LiDAR origin, degrees.
    pub lon: f64,
    /// Height, metres.
    pub height_m: f64,
    /// Rotation ENU-from-LiDAR (w, x, y, z).
    pub q_wxyz: [f64; 4],
    /// Fingerprint of the extraction parameters, when the uploader says.
    pub extraction_fingerprint: Option<u64>,
}

impl KeyframeUpload {
    /// Keyframe `id` of `drive` whose LiDAR sits at `t_enu_from_lidar` in
    /// the local ENU frame `origin`: its WGS84 position, height and rotation,
    /// its encoded `objects`, no extraction fingerprint.
    pub fn at_pose(
        drive: &str,
        id: u64,
        objects: Vec<u8>,
        t_enu_from_lidar: &crate::Pose,
        origin: &crate::geo::Enu,
    ) -> KeyframeUpload {
        let p = t_enu_from_lidar.translation.vector;
        let (lat, lon) = origin.to_geodetic(p.x, p.y);
        let q = t_enu_from_lidar.rotation.quaternion();
        KeyframeUpload {
            drive: drive.to_string(),
            id,
            objects,
            lat,
            lon,
            height_m: p.z,
            q_wxyz: [q.w, q.i, q.j, q.k],
            extraction_fingerprint: None,
        }
    }
}
