//! `objloc extract`: one labelled scan → its object set, on disk in the format
//! the output's extension names.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::extract::{extract_objects, ExtractParams};
use objloc_core::io::{parse_labels, parse_scan, write_frame_csv};
use objloc_core::ObjectSet;

use crate::{ClassesArg, LabelFormatArg};

/// Arguments of `objloc extract`.
#[derive(clap::Args)]
pub struct Args {
    /// KITTI Velodyne scan (.bin, or .bin.zst).
    #[arg(long)]
    scan: PathBuf,
    /// SemanticKITTI labels (.label), raw ids or 0–18 training ids.
    #[arg(long)]
    labels: PathBuf,
    /// Output: .csv (frames layout), .ol13 (wire13) or .olc (compact).
    #[arg(short = 'o', long)]
    output: Option<PathBuf>,
    /// How label values are read.
    #[arg(long, value_enum, default_value = "auto")]
    label_format: LabelFormatArg,
    /// Which classes become objects.
    #[arg(long, value_enum, default_value = "static")]
    classes: ClassesArg,
    /// Extraction parameters as JSON (ExtractParams); defaults otherwise.
    #[arg(long)]
    params: Option<PathBuf>,
}

/// The bytes of `path`, zstd-decompressed when it ends in `.zst` (the
/// bundled fixtures are stored that way).
pub fn read_maybe_zstd(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if path.extension().is_some_and(|e| e == "zst") {
        return zstd::decode_all(&bytes[..]).with_context(|| format!("{}: not valid zstd", path.display()));
    }
    Ok(bytes)
}

/// The `.label` file beside a `.bin` scan (`x.bin` → `x.label`, `x.bin.zst` → `x.label.zst`).
pub fn labels_beside(scan: &Path) -> std::path::PathBuf {
    let name = scan.file_name().map(|n| n.to_string_lossy().replacen(".bin", ".label", 1)).unwrap_or_default();
    scan.with_file_name(name)
}

/// Reads a scan and its labels (plain or `.zst`) and extracts its objects.
pub fn extract_scan(scan: &Path, labels: &Path, format: LabelFormatArg, params: &ExtractParams) -> Result<ObjectSet> {
    let s = parse_scan(scan, &read_maybe_zstd(scan)?)?;
    let l = parse_labels(labels, &read_maybe_zstd(labels)?, s.points_m.len(), format.into())?;
    Ok(extract_objects(&s, &l, params))
}

/// Loads extraction parameters from JSON, or the defaults.
pub fn load_params(path: Option<&Path>, classes: ClassesArg) -> Result<ExtractParams> {
    let mut params = match path {
        Some(p) => {
            serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
                .with_context(|| format!("parsing extraction parameters {}", p.display()))?
        }
        None => ExtractParams::default(),
    };
    params.classes = classes.into();
    params.validate().map_err(anyhow::Error::msg)?;
    Ok(params)
}

/// Writes `set` in the format `path`'s extension names.
pub fn write_set(path: &Path, set: &ObjectSet) -> Result<()> {
    let bytes = match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => return write_frame_csv(path, set).with_context(|| format!("writing {}", path.display())),
        Some("ol13") => encode(set, Codec::Wire13)?,
        Some("olc") => encode(set, Codec::Compact(CompactParams::default()))?,
        _ => bail!("{}: unknown output extension (use .csv, .ol13 or .olc)", path.display()),
    };
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Runs `objloc extract`.
pub fn run(args: Args) -> Result<()> {
    let params = load_params(args.params.as_deref(), args.classes)?;
    let t = std::time::Instant::now();
    let set = extract_scan(&args.scan, &args.labels, args.label_format, &params)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    println!("{} objects from {} ({ms:.1} ms including reading)", set.len(), args.scan.display());
    println!(
        "extraction fingerprint {} (give it to `objloc map build --extraction-fingerprint`)",
        ExtractParams::fingerprint_text(params.fingerprint())
    );
    for (class, n) in set.class_counts() {
        println!("  {:<14} {n}", class.name());
    }
    let w13 = encode(&set, Codec::Wire13)?.len();
    let compact = encode(&set, Codec::Compact(CompactParams::default()))?.len();
    println!("bytes: wire13 {w13}, compact {compact} (1 cm), raw scan {}", read_maybe_zstd(&args.scan)?.len());
    if let Some(out) = &args.output {
        write_set(out, &set)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
