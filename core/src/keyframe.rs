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
