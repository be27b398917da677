//! What every command checks before it writes: nothing is overwritten unasked, and no output
//! lands on one of the command's own inputs (house rule: inputs are never overwritten).
use anyhow::{bail, Result};
use std::path::Path;

/// Whether `a` and `b` resolve to the same existing path.
pub fn same(a: &Path, b: &Path) -> bool {
    matches!((std::fs::canonicalize(a), std::fs::canonicalize(b)), (Ok(x), Ok(y)) if x == y)
}

/// `path` made absolute through its deepest existing ancestor (symbolic links resolved), so that
/// a path that does not exist yet can still be placed relative to existing folders.
fn resolve(path: &Path) -> Option<std::path::PathBuf> {
    let abs = if path.is_absolute() { path.to_path_buf() } else { std::env::current_dir().ok()?.join(path) };
    let mut rest = Vec::new();
    let mut base = abs.as_path();
    loop {
        if let Ok(c) = std::fs::canonicalize(base) {
            let mut out = c;
            for part in rest.iter().rev() {
                out.push(part);
            }
            return Some(out);
        }
        rest.push(base.file_name()?.to_os_string());
        base = base.parent()?;
    }
}

/// Whether `path` (existing or not) is existing `dir` or lies inside it: an output inside an
/// input folder (every file a command reads from a dataset or run folder is an input, not only
/// the ones it names), or an input inside a folder a command would clear.
pub fn within(path: &Path, dir: &Path) -> bool {
    matches!((resolve(path), std::fs::canonicalize(dir)), (Some(p), Ok(d)) if p.starts_with(&d))
}

/// An output file: refused when it is one of `inputs` or lies in an input folder, when it
/// exists and is not a regular file (a device, a FIFO, a socket: replacing it with a file
/// would destroy it), or when it exists and `overwrite` is off.
pub fn check_file(flag: &str, out: &Path, overwrite: bool, inputs: &[&Path]) -> Result<()> {
    if let Some(i) = inputs.iter().find(|i| within(out, i)) {
        if same(out, i) {
            bail!("{flag} {} is an input of this command ({}); choose another output", out.display(), i.display());
        }
        bail!("{flag} {} lies in {}, an input folder of this command; choose an output elsewhere", out.display(), i.display());
    }
    if out.is_dir() {
        bail!("{flag} {} is a folder; give a file name", out.display());
    }
    match std::fs::metadata(out) {
        Ok(m) if !m.is_file() => {
            bail!("{flag} {} exists and is not a regular file (a device, FIFO or socket); it is never replaced", out.display())
        }
        Ok(_) if !overwrite => bail!("{flag} {} already exists; pass --overwrite to replace it", out.display()),
        _ => {}
    }
    Ok(())
}

/// An output folder: refused when it is a file, when it is or holds one of `inputs`, or when it
/// exists with content and `overwrite` is off.
pub fn check_dir(flag: &str, out: &Path, overwrite: bool, inputs: &[&Path]) -> Result<()> {
    if out.is_file() {
        bail!("{flag} {} is a file, not a folder", out.display());
    }
    if let Some(i) = inputs.iter().find(|i| within(i, out)) {
        bail!("{flag} {} holds {}, an input of this command; choose another folder", out.display(), i.display());
    }
    if let Some(i) = inputs.iter().find(|i| within(out, i)) {
        bail!("{flag} {} lies in {}, an input folder of this command; choose an output elsewhere", out.display(), i.display());
    }
    let non_empty = std::fs::read_dir(out).map(|mut d| d.next().is_some()).unwrap_or(false);
    if non_empty && !overwrite {
        bail!("{flag} {} already exists and is not empty; pass --overwrite to write into it", out.display());
    }
    Ok(())
}

/// The most threads a command starts: four per core, and never above 1024 (a typo such as
/// `--threads 100000` would otherwise start that many OS threads).
pub fn check_threads(flag: &str, n: usize) -> Result<usize> {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let cap = (4 * cores).min(1024);
    if n == 0 {
        bail!("{flag} 0: at least one thread is needed");
    }
    if n > cap {
        bail!("{flag} {n}: this machine has {cores} core(s); at most {cap} threads are allowed");
    }
    Ok(n)
}

/// `RAYON_NUM_THREADS`, which sizes every thread pool that is not given `--threads`, capped like
/// the flags (unset, empty or 0 leaves rayon's default of one thread per core).
pub fn check_env_threads() -> Result<()> {
    match std::env::var("RAYON_NUM_THREADS") {
        Ok(v) if !v.trim().is_empty() => match v.trim().parse::<usize>() {
            Ok(0) => Ok(()),
            Ok(n) => check_threads("RAYON_NUM_THREADS", n).map(|_| ()),
            Err(_) => bail!("RAYON_NUM_THREADS={v}: expected a thread count"),
        },
        _ => Ok(()),
    }
}

/// `name` in a fresh, private folder under the system's temporary directory (for a file a
/// command needs only while it runs, such as a results file it scores and does not keep).
pub fn scratch_file(name: &str) -> Result<std::path::PathBuf> {
    let base = std::env::temp_dir();
    for attempt in 0..100u32 {
        let dir = base.join(format!("bdc-occ-{}-{attempt}", std::process::id()));
        if std::fs::create_dir(&dir).is_ok() {
            return Ok(dir.join(name));
        }
    }
    bail!("cannot make a scratch folder under {}", base.display())
}

/// Removes a [`scratch_file`] and its folder.
pub fn remove_scratch(path: &Path) {
    let _ = std::fs::remove_file(path);
    if let Some(d) = path.parent() {
        let _ = std::fs::remove_dir(d);
    }
}
