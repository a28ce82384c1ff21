//! KITTI odometry files: Velodyne scans (`.bin`), SemanticKITTI labels
//! (`.label`), poses (`NN.txt`) and the velodyne→cam0 calibration `Tr`.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};

use super::{read_bytes, read_text, ReadError};
use crate::class::Class;
use crate::object::Pose;

/// A Velodyne scan: points in the LiDAR frame (metres) with remission.
#[derive(Debug, Clone, Default)]
pub struct Scan {
    /// x, y, z per point, metres.
    pub points_m: Vec<[f32; 3]>,
    /// Remission per point (0–1), unused by extraction.
    pub remission: Vec<f32>,
}

/// Per-point classes of a scan (`None`: unlabeled or a class objloc ignores).
#[derive(Debug, Clone, Default)]
pub struct Labels {
    /// One entry per scan point.
    pub classes: Vec<Option<Class>>,
}

/// How the numbers in a `.label` file are to be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LabelFormat {
    /// Raw SemanticKITTI ids in the lower 16 bits (ground-truth `.label` files).
    Raw,
    /// 0–18 training ids (`learning_map` minus one), as segmentation networks output.
    Train,
    /// `Raw` if any value exceeds 18, else `Train`. Raw ground-truth scans always
    /// hold road (40), building (50) or vegetation (70) points, so a file of
    /// values ≤ 18 only is a network's output.
    #[default]
    Auto,
}

/// Reads a KITTI `.bin` scan: little-endian f32 quadruples (x, y, z, remission).
///
/// # Errors
/// When the file cannot be read, its length is not a multiple of 16 bytes, or a
/// coordinate is not finite.
pub fn read_scan(path: &Path) -> Result<Scan, ReadError> {
    parse_scan(path, &read_bytes(path)?)
}

/// Parses the bytes of a KITTI `.bin` scan; `path` names it in errors.
///
/// # Errors
/// As [`read_scan`].
pub fn parse_scan(path: &Path, bytes: &[u8]) -> Result<Scan, ReadError> {
    if !bytes.len().is_multiple_of(16) {
        return Err(ReadError::whole(
            path,
            format!("length {} bytes is not a multiple of 16 (x, y, z, remission as f32): truncated?", bytes.len()),
        ));
    }
    let n = bytes.len() / 16;
    let mut scan = Scan { points_m: Vec::with_capacity(n), remission: Vec::with_capacity(n) };
    for (i, chunk) in bytes.chunks_exact(16).enumerate() {
        let f = |k: usize| f32::from_le_bytes(chunk[4 * k..4 * k + 4].try_into().expect("4 bytes"));
        let p = [f(0), f(1), f(2)];
        if p.iter().any(|c| !c.is_finite()) {
            return Err(ReadError::at_byte(path, i * 16, format!("point {i} has a non-finite coordinate {p:?}")));
        }
        scan.points_m.push(p);
        scan.remission.push(f(3));
    }
    Ok(scan)
}

/// Reads a `.label` file of `expected_points` entries (one u32 LE per point).
///
/// # Errors
/// When the file cannot be read, its length is not a multiple of 4, or its
/// count differs from the scan's.
pub fn read_labels(path: &Path, expected_points: usize, format: LabelFormat) -> Result<Labels, ReadError> {
    parse_labels(path, &read_bytes(path)?, expected_points, format)
}

/// Parses the bytes of a `.label` file; `path` names it in errors.
///
/// # Errors
/// As [`read_labels`].
pub fn parse_labels(
    path: &Path,
    bytes: &[u8],
    expected_points: usize,
    format: LabelFormat,
) -> Result<Labels, ReadError> {
    if !bytes.len().is_multiple_of(4) {
        return Err(ReadError::whole(path, format!("length {} bytes is not a multiple of 4", bytes.len())));
    }
    let raw: Vec<u16> =
        bytes.chunks_exact(4).map(|c| (u32::from_le_bytes(c.try_into().expect("4 bytes")) & 0xFFFF) as u16).collect();
    if raw.len() != expected_points {
        return Err(ReadError::whole(
            path,
            format!(
                "{} labels for a scan of {expected_points} points: label and scan files do not belong together",
                raw.len()
            ),
        ));
    }
    let format = match format {
        LabelFormat::Auto if raw.iter().any(|&v| v > 18) => LabelFormat::Raw,
        LabelFormat::Auto => LabelFormat::Train,
        f => f,
    };
    let classes = match format {
        LabelFormat::Train => {
            if let Some(i) = raw.iter().position(|&v| v > 18) {
                return Err(ReadError::at_byte(path, 4 * i, format!("training id {} > 18", raw[i])));
            }
            raw.iter().map(|&v| Class::from_train_id(v)).collect()
        }
        _ => raw.iter().map(|&v| Class::from_raw_label(v)).collect(),
    };
    Ok(Labels { classes })
}

/// A pose from 12 (3×4) or 16 (4×4) row-major numbers. The rotation is
/// re-orthonormalised, because files carry 6 decimals.
///
/// # Errors
/// When the count is wrong, a number is not finite, or the 3×3 block is far
/// from a rotation.
pub fn pose_from_row_major(values: &[f64]) -> Result<Pose, String> {
    if values.len() != 12 && values.len() != 16 {
        return Err(format!("expected 12 or 16 numbers, found {}", values.len()));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err("non-finite number in pose".into());
    }
    let r = Matrix3::new(
        values[0], values[1], values[2], values[4], values[5], values[6], values[8], values[9], values[10],
    );
    let det = r.determinant();
    if (det - 1.0).abs() > 0.05 {
        return Err(format!("rotation block has determinant {det:.4}, not a rotation"));
    }
    let rot = Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity());
    Ok(Isometry3::from_parts(
        Translation3::new(values[3], values[7], values[11]),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// The 16 row-major numbers of a pose's 4×4 matrix.
pub fn pose_to_row_major(pose: &Pose) -> [f64; 16] {
    let m: Matrix4<f64> = pose.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[4 * r + c] = m[(r, c)];
        }
    }
    out
}

/// The pose of a KITTI scan's LiDAR in an ENU frame (x east, y north, z up)
/// whose north is the sequence's initial heading: KITTI poses are cam0 poses
/// in the frame of cam0 at frame 0 (x right, y down, z forward), so
/// `t_enu_from_lidar = A · P_i · Tr` with A = [[1,0,0],[0,0,1],[0,−1,0]].
pub fn kitti_enu_from_lidar(p_world_from_cam0: &Pose, tr_cam0_from_lidar: &Pose) -> Pose {
    let a = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0);
    let a = Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(a)),
    );
    a * p_world_from_cam0 * tr_cam0_from_lidar
}

/// Reads a transform file: 16 (or 12) numbers, row-major, `#` lines ignored
/// (the layout of the shared `T_*.txt` ground-truth files).
///
/// # Errors
/// An unreadable file, a non-number, or not a rigid transform.
pub fn read_transform(path: &Path) -> Result<Pose, ReadError> {
    let text = read_text(path)?;
    let mut v = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim_start().starts_with('#')) {
        v.extend(parse_numbers(path, i + 1, line)?);
    }
    pose_from_row_major(&v).map_err(|e| ReadError::whole(path, e))
}

fn parse_numbers(path: &Path, line_no: usize, line: &str) -> Result<Vec<f64>, ReadError> {
    line.split_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| ReadError::at_line(path, line_no, format!("'{t}' is not a number"))))
        .collect()
}

/// Reads a KITTI poses file: one 3×4 row-major pose of cam0 per line.
///
/// # Errors
/// When a line does not hold 12 finite numbers forming a rigid transform.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>, ReadError> {
    let text = read_text(path)?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = parse_numbers(path, i + 1, line)?;
        if v.len() != 12 {
            return Err(ReadError::at_line(path, i + 1, format!("expected 12 numbers, found {}", v.len())));
        }
        poses.push(pose_from_row_major(&v).map_err(|e| ReadError::at_line(path, i + 1, e))?);
    }
    Ok(poses)
}

/// Reads the velodyne→cam0 `Tr` from a KITTI `calib.txt` (the line `Tr: …`), or
/// the line `Tr_<key>: …` of the shared calibration file when `key` is given.
///
/// # Errors
/// When no such line exists or it is not a 3×4 rigid transform.
pub fn read_calib_tr(path: &Path, key: Option<&str>) -> Result<Pose, ReadError> {
    let text = read_text(path)?;
    let want = key.map_or("Tr".to_string(), |k| format!("Tr_{k}"));
    for (i, line) in text.lines().enumerate() {
        if let Some((name, rest)) = line.split_once(':') {
            if name.trim() == want {
                let v = parse_numbers(path, i + 1, rest)?;
                return pose_from_row_major(&v).map_err(|e| ReadError::at_line(path, i + 1, e));
            }
        }
    }
    Err(ReadError::whole(path, format!("no line '{want}: …'")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_round_trips_row_major() {
        let pose = Pose::new(nalgebra::Vector3::new(1.0, -2.0, 0.5), nalgebra::Vector3::new(0.01, -0.02, 2.5));
        let back = pose_from_row_major(&pose_to_row_major(&pose)).unwrap();
        assert!((back.translation.vector - pose.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-9);
    }

    #[test]
    fn pose_rejects_non_rotations() {
        let mut v = pose_to_row_major(&Pose::identity());
        v[0] = 2.0;
        assert!(pose_from_row_major(&v).unwrap_err().contains("determinant"));
        assert!(pose_from_row_major(&v[..10]).unwrap_err().contains("12 or 16"));
    }
}
