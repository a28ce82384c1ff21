//! The dataset layout `objloc eval` reads (fixed in `docs/design.md`):
//! `frames/NNNNNN.csv` object sets and pair files of ground-truth transforms.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{pose_from_row_major, read_text, ReadError};
use crate::class::Class;
use crate::object::{Object, ObjectSet, Pose};

/// The header line of a frame CSV.
pub const FRAME_CSV_HEADER: &str = "x,y,z,class_idx,semantickitti_id,class_name";

/// One evaluation pair: register `que_frame` against `src_frame`.
#[derive(Debug, Clone)]
pub struct Pair {
    /// The map-side frame.
    pub src_frame: u32,
    /// The query frame.
    pub que_frame: u32,
    /// Horizontal distance of the two cam0 poses, metres (informative).
    pub dist_xz_m: f64,
    /// Ground truth: maps query LiDAR points into the source LiDAR frame.
    pub t_src_from_que: Pose,
}

/// A dataset folder: its frames and one pair file.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    /// The name of the pair file read.
    pub pairs_file: String,
    /// The pairs, in file order (a pair's index seeds its randomness).
    pub pairs: Vec<Pair>,
    /// Every frame a pair names.
    pub frames: BTreeMap<u32, ObjectSet>,
}

impl Dataset {
    /// Opens `dir`, reads `pairs_file` (relative to `dir` unless absolute) and
    /// every frame it names.
    ///
    /// # Errors
    /// When the pair file or a named frame is missing or malformed.
    pub fn open(dir: &Path, pairs_file: &Path) -> Result<Dataset, ReadError> {
        let pairs_path = if pairs_file.is_absolute() { pairs_file.to_owned() } else { dir.join(pairs_file) };
        let pairs = read_pairs_csv(&pairs_path)?;
        let mut frames = BTreeMap::new();
        for p in &pairs {
            for f in [p.src_frame, p.que_frame] {
                if let std::collections::btree_map::Entry::Vacant(e) = frames.entry(f) {
                    e.insert(read_frame_csv(&frame_path(dir, f))?);
                }
            }
        }
        let pairs_file = pairs_file
            .file_name()
            .map_or_else(|| pairs_file.display().to_string(), |n| n.to_string_lossy().into_owned());
        Ok(Dataset { dir: dir.to_owned(), pairs_file, pairs, frames })
    }

    /// Every frame CSV of `dir/frames/`, whether or not a pair names it.
    ///
    /// # Errors
    /// When the folder cannot be listed or a frame is malformed.
    pub fn read_all_frames(dir: &Path) -> Result<BTreeMap<u32, ObjectSet>, ReadError> {
        let frames_dir = dir.join("frames");
        let entries =
            std::fs::read_dir(&frames_dir).map_err(|e| ReadError::whole(&frames_dir, format!("cannot list: {e}")))?;
        let mut frames = BTreeMap::new();
        for entry in entries {
            let path = entry.map_err(|e| ReadError::whole(&frames_dir, e.to_string()))?.path();
            let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else {
                continue;
            };
            if path.extension().and_then(|e| e.to_str()) != Some("csv") {
                continue;
            }
            let Ok(frame) = stem.parse::<u32>() else {
                continue;
            };
            frames.insert(frame, read_frame_csv(&path)?);
        }
        Ok(frames)
    }
}

/// `dir/frames/NNNNNN.csv`.
pub fn frame_path(dir: &Path, frame: u32) -> PathBuf {
    dir.join("frames").join(format!("{frame:06}.csv"))
}

/// Reads one frame CSV. `semantickitti_id` is authoritative; `class_idx` and
/// `class_name` are not checked.
///
/// # Errors
/// When a row lacks fields, a coordinate is not a finite number, or the id is
/// not a class of the label set.
pub fn read_frame_csv(path: &Path) -> Result<ObjectSet, ReadError> {
    let text = read_text(path)?;
    let mut objects = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let line_no = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() < 5 {
            return Err(ReadError::at_line(
                path,
                line_no,
                format!("expected 6 fields ({FRAME_CSV_HEADER}), found {}", fields.len()),
            ));
        }
        let mut position_m = [0f32; 3];
        for (k, axis) in ["x", "y", "z"].iter().enumerate() {
            let v: f32 = fields[k]
                .parse()
                .map_err(|_| ReadError::at_line(path, line_no, format!("{axis} = '{}' is not a number", fields[k])))?;
            if !v.is_finite() {
                return Err(ReadError::at_line(path, line_no, format!("{axis} = {v} is not finite")));
            }
            position_m[k] = v;
        }
        let id: u16 = fields[4].parse().map_err(|_| {
            ReadError::at_line(path, line_no, format!("semantickitti_id '{}' is not an integer", fields[4]))
        })?;
        let class = Class::from_raw_label(id).ok_or_else(|| {
            ReadError::at_line(
                path,
                line_no,
                format!("semantickitti_id {id} is not a class of label set {}", crate::class::LABEL_SET_VERSION),
            )
        })?;
        objects.push(Object { position_m, class });
    }
    Ok(ObjectSet::new(objects))
}

/// Writes one frame CSV in the layout [`read_frame_csv`] reads.
///
/// # Errors
/// When the file cannot be written.
pub fn write_frame_csv(path: &Path, set: &ObjectSet) -> std::io::Result<()> {
    let mut s = String::from(FRAME_CSV_HEADER);
    s.push('\n');
    for o in &set.objects {
        let info = o.class.info();
        let [x, y, z] = o.position_m;
        let _ = writeln!(s, "{x:.6},{y:.6},{z:.6},{},{},{}", info.class_idx, info.id, info.name);
    }
    std::fs::write(path, s)
}

/// Reads a pair file: one header line (skipped, not parsed), then per line
/// `src_frame, que_frame, dist_xz_m, T` with T 16 space-separated numbers;
/// further fields are ignored.
///
/// # Errors
/// When a line lacks fields or a field does not parse.
pub fn read_pairs_csv(path: &Path) -> Result<Vec<Pair>, ReadError> {
    let text = read_text(path)?;
    let mut pairs = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let line_no = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() < 4 {
            return Err(ReadError::at_line(path, line_no, format!("expected at least 4 fields, found {}", f.len())));
        }
        let frame = |k: usize, name: &str| {
            f[k].parse::<u32>()
                .map_err(|_| ReadError::at_line(path, line_no, format!("{name} '{}' is not a frame number", f[k])))
        };
        let src_frame = frame(0, "src_frame")?;
        let que_frame = frame(1, "que_frame")?;
        let dist_xz_m = f[2]
            .parse::<f64>()
            .map_err(|_| ReadError::at_line(path, line_no, format!("dist_xz_m '{}' is not a number", f[2])))?;
        let t_src_from_que = parse_t16(path, line_no, f[3])?;
        pairs.push(Pair { src_frame, que_frame, dist_xz_m, t_src_from_que });
    }
    Ok(pairs)
}

/// One `T` field: 16 space-separated numbers, a 4×4 row-major rigid transform.
fn parse_t16(path: &Path, line_no: usize, field: &str) -> Result<Pose, ReadError> {
    let numbers: Vec<f64> = field
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>().map_err(|_| ReadError::at_line(path, line_no, format!("T holds '{t}', not a number")))
        })
        .collect::<Result<_, _>>()?;
    if numbers.len() != 16 {
        return Err(ReadError::at_line(
            path,
            line_no,
            format!("T has {} numbers, expected 16 (4×4 row-major)", numbers.len()),
        ));
    }
    pose_from_row_major(&numbers).map_err(|e| ReadError::at_line(path, line_no, format!("T: {e}")))
}

/// Reads a dataset's optional `poses.csv`: one header line (skipped), then
/// `frame, T` per line, T mapping that frame's LiDAR points into the
/// folder's world frame (metres, z up; x, y east and north of a fixed origin).
///
/// # Errors
/// When a line lacks fields, a field does not parse, or a frame repeats.
pub fn read_poses_csv(path: &Path) -> Result<BTreeMap<u32, Pose>, ReadError> {
    let text = read_text(path)?;
    let mut poses = BTreeMap::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let line_no = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() < 2 {
            return Err(ReadError::at_line(path, line_no, format!("expected 2 fields (frame, T), found {}", f.len())));
        }
        let frame = f[0]
            .parse::<u32>()
            .map_err(|_| ReadError::at_line(path, line_no, format!("frame '{}' is not a frame number", f[0])))?;
        if poses.insert(frame, parse_t16(path, line_no, f[1])?).is_some() {
            return Err(ReadError::at_line(path, line_no, format!("frame {frame} has a second pose")));
        }
    }
    Ok(poses)
}
