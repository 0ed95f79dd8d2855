//! Output files are written next to their destination and renamed into place, so that a
//! failed run leaves no half-written file behind.

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// A file being written at a temporary path beside its destination.
pub struct Staged {
    dest: PathBuf,
    tmp: PathBuf,
}

impl Staged {
    /// The temporary name keeps the extension (plotters picks the format from it).
    pub fn new(dest: &Path) -> Result<Self> {
        let name = dest
            .file_name()
            .with_context(|| format!("{}: not a file name", dest.display()))?;
        let tmp = dest.with_file_name(format!(
            ".{}.partial-{}.{}",
            name.to_string_lossy(),
            std::process::id(),
            dest.extension().and_then(|e| e.to_str()).unwrap_or("tmp")
        ));
        Ok(Staged {
            dest: dest.to_path_buf(),
            tmp,
        })
    }
    pub fn path(&self) -> &Path {
        &self.tmp
    }
    pub fn create(&self) -> Result<File> {
        File::create(&self.tmp).with_context(|| format!("creating {}", self.tmp.display()))
    }
    pub fn commit(self) -> Result<()> {
        std::fs::rename(&self.tmp, &self.dest)
            .with_context(|| format!("renaming into {}", self.dest.display()))?;
        std::mem::forget(self);
        Ok(())
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.tmp);
    }
}

pub fn write_text(dest: &Path, text: &str) -> Result<()> {
    write_stream(dest, |w| w.write_all(text.as_bytes()))
}

/// Writes what `write` streams into a staged file (buffered), then renames it into place.
/// `-` is stdout; a destination that exists and is not a regular file (a device, a pipe) is
/// written in place, never renamed over; a symbolic link to a regular file keeps the link
/// and replaces its target.
pub fn write_stream(
    dest: &Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> Result<()> {
    use std::io::Write;
    if is_stdout(dest) {
        let mut w = std::io::BufWriter::new(std::io::stdout().lock());
        return write(&mut w)
            .and_then(|()| w.flush())
            .context("writing the result to stdout");
    }
    let mut dest = dest.to_path_buf();
    if let Ok(meta) = std::fs::symlink_metadata(&dest) {
        if meta.file_type().is_symlink() {
            if let Ok(target) = std::fs::canonicalize(&dest) {
                dest = target;
            }
        }
        let regular = std::fs::metadata(&dest)
            .map(|m| m.is_file())
            .unwrap_or(true);
        if !regular {
            let file = std::fs::OpenOptions::new()
                .write(true)
                .open(&dest)
                .with_context(|| format!("opening {}", dest.display()))?;
            let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
            return write(&mut w)
                .and_then(|()| w.flush())
                .with_context(|| format!("writing {}", dest.display()));
        }
    }
    let dest = dest.as_path();
    let s = Staged::new(dest)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, s.create()?);
    write(&mut w)
        .and_then(|()| w.flush())
        .with_context(|| format!("writing {}", dest.display()))?;
    drop(w);
    s.commit()
}

pub fn write_figure(dest: &Path, draw: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let s = Staged::new(dest)?;
    draw(s.path()).with_context(|| format!("drawing {}", dest.display()))?;
    s.commit()
}

/// Writes `files` into the folder `dest` (created if needed), each file staged and renamed;
/// a model file of the other kind left there (`c.npy` vs `r.npy`) is removed afterwards.
pub fn write_dir(dest: &Path, files: &[(&str, Vec<u8>)]) -> Result<()> {
    std::fs::create_dir_all(dest).with_context(|| format!("creating {}", dest.display()))?;
    for (name, bytes) in files {
        let path = dest.join(name);
        let s = Staged::new(&path)?;
        std::fs::write(s.path(), bytes).with_context(|| format!("writing {}", path.display()))?;
        s.commit()?;
    }
    for stale in ["c.npy", "r.npy"] {
        if !files.iter().any(|(n, _)| *n == stale) {
            let _ = std::fs::remove_file(dest.join(stale));
        }
    }
    Ok(())
}

/// Reads an input file; a file that cannot be read is bad input (exit 2), so the I/O error
/// becomes a message rather than a cause (which would mean exit 3, an output failure).
pub fn read_input(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))
}

/// Whether `path` names stdout (`-`).
pub fn is_stdout(path: &Path) -> bool {
    path.as_os_str() == "-"
}
