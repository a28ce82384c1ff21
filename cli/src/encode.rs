//! `objloc encode`: an object set from one format into another (.csv frames
//! layout, .ol13 wire13, .olc compact) — what other languages' codecs are
//! checked against (python/tests).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use objloc_core::codec::decode;
use objloc_core::io::read_frame_csv;
use objloc_core::ObjectSet;

/// Arguments of `objloc encode`.
#[derive(clap::Args)]
pub struct Args {
    /// Input set: .csv (frames layout), .ol13 or .olc.
    input: PathBuf,
    /// Output: .csv, .ol13 (wire13) or .olc (compact).
    #[arg(short = 'o', long)]
    output: PathBuf,
}

/// Reads a set in the format `path`'s extension names.
fn read_set(path: &Path) -> Result<ObjectSet> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => Ok(read_frame_csv(path)?),
        Some("ol13" | "olc") => {
            let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            decode(&bytes).with_context(|| format!("{}: not an object set", path.display()))
        }
        _ => bail!("{}: unknown input extension (use .csv, .ol13 or .olc)", path.display()),
    }
}

/// Runs `objloc encode`.
pub fn run(args: Args) -> Result<()> {
    let set = read_set(&args.input)?;
    crate::extract::write_set(&args.output, &set)?;
    println!("{} objects: {} → {}", set.len(), args.input.display(), args.output.display());
    Ok(())
}
