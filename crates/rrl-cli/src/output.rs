//! Output files are written next to their destination and renamed into place, so that a
//! failed run leaves no half-written file behind.

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// The staged files of this process not yet committed: what an interrupt removes.
static STAGED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

fn registry() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    STAGED.lock().unwrap_or_else(|e| e.into_inner())
}

/// Removes every staged file of this process (on SIGINT/SIGTERM, or after a panic).
pub fn remove_staged() {
    for p in registry().drain(..) {
        let _ = std::fs::remove_file(&p);
    }
}

/// Whether process `pid` is alive (signal 0 probes without sending anything).
fn alive(pid: u32) -> bool {
    #[cfg(unix)]
    {
        // SAFETY: kill with signal 0 only checks that the process exists.
        let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
        r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

/// Removes staged files `.NAME.partial-PID-*` beside `dest` left by runs that were killed
/// (their process is gone); files of live runs are left alone.
fn remove_stale(dir: &Path, prefix: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(rest) = name.to_str().and_then(|n| n.strip_prefix(prefix)) else {
            continue;
        };
        let pid = rest.split('-').next().and_then(|p| p.parse::<u32>().ok());
        if pid.is_some_and(|p| p != std::process::id() && !alive(p)) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// A file being written at a temporary path beside its destination
/// (`.NAME.partial-PID-RANDOM.EXT`, removed unless committed: on drop, on SIGINT/SIGTERM, and
/// by the next run once this process is gone).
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
        let stale = format!(".{}.partial-", name.to_string_lossy());
        remove_stale(dir, &stale);
        let prefix = format!("{stale}{}-", std::process::id());
        let mut builder = tempfile::Builder::new();
        builder.prefix(&prefix).suffix(&suffix);
        // The mode a plain `File::create` gives (0666 less the umask), not tempfile's 0600.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            builder.permissions(std::fs::Permissions::from_mode(0o666));
        }
        let mut reg = registry();
        let tmp = builder
            .tempfile_in(dir)
            .with_context(|| format!("creating a file beside {}", dest.display()))?;
        reg.push(tmp.path().to_path_buf());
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
        let (dest, tmp) = (self.dest, self.tmp);
        let path = tmp.path().to_path_buf();
        let mut reg = registry();
        tmp.persist(&dest)
            .map_err(|e| e.error)
            .with_context(|| format!("renaming into {}", dest.display()))?;
        reg.retain(|p| *p != path);
        Ok(())
    }
}

/// Files staged together and renamed into place together at the end ([`Self::commit`]), so
/// that an interrupted run leaves either all of them from the previous run or all new ones
/// (an interrupt between the renames, microseconds apart, is what a marker file detects).
#[derive(Default)]
pub struct StagedSet {
    files: Vec<Staged>,
}

impl StagedSet {
    /// Adds a staged file.
    pub fn push(&mut self, s: Staged) {
        self.files.push(s);
    }

    /// Renames every file into place, in the order they were staged.
    pub fn commit(self) -> Result<()> {
        for f in self.files {
            f.commit()?;
        }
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
    match stage_stream(dest, write)? {
        Some(s) => s.commit(),
        None => Ok(()),
    }
}

/// [`write_stream`] without the final rename: the staged file, for the caller to commit with
/// others (`None` where the destination was written directly: stdout, a device).
pub fn stage_stream(
    dest: &Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> Result<Option<Staged>> {
    use std::io::Write;
    if is_stdout(dest) {
        let mut w = std::io::BufWriter::new(std::io::stdout().lock());
        return write(&mut w)
            .and_then(|()| w.flush())
            .context("writing the result to stdout")
            .map(|()| None);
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
                .with_context(|| format!("writing {}", dest.display()))
                .map(|()| None);
        }
    }
    let dest = dest.as_path();
    let s = Staged::new(dest)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, s.create()?);
    write(&mut w)
        .and_then(|()| w.flush())
        .with_context(|| format!("writing {}", dest.display()))?;
    drop(w);
    Ok(Some(s))
}

pub fn write_figure(dest: &Path, draw: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    stage_figure(dest, draw)?.commit()
}

/// [`write_figure`] without the final rename.
pub fn stage_figure(dest: &Path, draw: impl FnOnce(&Path) -> Result<()>) -> Result<Staged> {
    let s = Staged::new(dest)?;
    draw(s.path()).with_context(|| format!("drawing {}", dest.display()))?;
    Ok(s)
}

/// [`stage_figure`] for several files of one figure (its PNG and SVG), drawn at once, one
/// thread each; staged in the order given, and the first error in that order is returned.
pub fn stage_figures(
    dests: &[PathBuf],
    draw: impl Fn(&Path) -> Result<()> + Sync,
) -> Result<Vec<Staged>> {
    let draw = &draw;
    std::thread::scope(|scope| {
        let rest: Vec<_> = dests
            .iter()
            .skip(1)
            .map(|d| scope.spawn(move || stage_figure(d, draw)))
            .collect();
        let first = dests.first().map(|d| stage_figure(d, draw));
        // Every thread is joined before an error returns: a panic left unjoined would make
        // the scope itself panic.
        let rest: Vec<Result<Staged>> = rest
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| anyhow::anyhow!("drawing a figure panicked"))?
            })
            .collect();
        let mut staged = Vec::with_capacity(dests.len());
        staged.extend(first.transpose()?);
        for r in rest {
            staged.push(r?);
        }
        Ok(staged)
    })
}

/// [`write_text`] without the final rename.
pub fn stage_text(dest: &Path, text: &str) -> Result<Staged> {
    let s = Staged::new(dest)?;
    std::fs::write(s.path(), text).with_context(|| format!("writing {}", dest.display()))?;
    Ok(s)
}

/// SIGINT and SIGTERM remove this process's staged files and exit with 130 or 143 (128 + the
/// signal). The signals are blocked in every thread and taken by one thread of their own
/// (`sigwait`), so the clean-up runs as ordinary code; call it before any other thread starts.
pub fn handle_interrupts() {
    #[cfg(unix)]
    // SAFETY: the signal set is initialized before use; blocking signals in the main thread
    // before other threads exist makes every later thread inherit the mask.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return;
        }
        let set = SigSet(set);
        let _ = std::thread::Builder::new()
            .name("rrl-signals".into())
            .spawn(move || {
                let set = set;
                let mut sig: libc::c_int = 0;
                // SAFETY: `set` is a valid, initialized signal set.
                if libc::sigwait(&set.0, &mut sig) == 0 {
                    remove_staged();
                    eprintln!(
                        "\nrrl: interrupted ({}); partial output removed",
                        if sig == libc::SIGINT {
                            "SIGINT"
                        } else {
                            "SIGTERM"
                        }
                    );
                    // SAFETY: _exit ends the process at once, as the signal's default would.
                    libc::_exit(128 + sig);
                }
            });
    }
}

/// A signal set moved into the signal thread.
#[cfg(unix)]
struct SigSet(libc::sigset_t);
// SAFETY: a sigset_t is plain data.
#[cfg(unix)]
unsafe impl Send for SigSet {}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// When one file of a figure fails and another's drawing panics, `stage_figures` returns
    /// the first error (it does not panic) and leaves no staged file behind.
    #[test]
    fn a_failed_figure_returns_its_error_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let dests = ["figure.png", "figure.svg"].map(|n| dir.path().join(n));
        let got = stage_figures(&dests, |p| {
            if p.extension().is_some_and(|e| e == "png") {
                anyhow::bail!("no png today")
            }
            panic!("the svg's drawing panicked")
        });
        let err = got.err().expect("an error");
        let png = dests[0].display();
        assert_eq!(format!("{err:#}"), format!("drawing {png}: no png today"));
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert!(left.is_empty(), "{left:?}");
    }
}
