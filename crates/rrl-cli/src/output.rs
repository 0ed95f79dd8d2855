//! Output files are written next to their destination and renamed into place, so that a
//! failed run leaves no half-written file behind.

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// A file being written at a temporary path beside its destination (a `tempfile`, removed
/// unless committed).
pub struct Staged {
    dest: PathBuf,
    tmp: tempfile::NamedTempFile,
}

impl Staged {
    /// The temporary name keeps the extension (plotters picks the format from it).
    pub fn new(dest: &Path) -> Result<Self> {
        let name = dest
            .file_name()
            .with_context(|| format!("{}: not a file name", dest.display()))?;
        let dir = match dest.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let suffix = format!(
            ".{}",
            dest.extension().and_then(|e| e.to_str()).unwrap_or("tmp")
        );
        let prefix = format!(".{}.partial-", name.to_string_lossy());
        let mut builder = tempfile::Builder::new();
        builder.prefix(&prefix).suffix(&suffix);
        // The mode a plain `File::create` gives (0666 less the umask), not tempfile's 0600.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            builder.permissions(std::fs::Permissions::from_mode(0o666));
        }
        let tmp = builder
            .tempfile_in(dir)
            .with_context(|| format!("creating a file beside {}", dest.display()))?;
        Ok(Staged {
            dest: dest.to_path_buf(),
            tmp,
        })
    }
    pub fn path(&self) -> &Path {
        self.tmp.path()
    }
    pub fn create(&self) -> Result<File> {
        self.tmp
            .reopen()
            .with_context(|| format!("opening {}", self.tmp.path().display()))
    }
    pub fn commit(self) -> Result<()> {
        let dest = self.dest;
        self.tmp
            .persist(&dest)
            .map_err(|e| e.error)
            .with_context(|| format!("renaming into {}", dest.display()))?;
        Ok(())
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
