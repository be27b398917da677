//! The run folder of `bdc-occ train`, laid out so that no kill, full disk or write error can
//! leave it half-updated:
//!
//! ```text
//! R/config.toml          the network config, written once when the run is created
//! R/run.json             the settings a resumption must repeat (batch, seed, lr, …)
//! R/metrics.jsonl        one line per iteration; a resumption drops lines past the last commit
//! R/epoch_0007/          the last committed epoch: checkpoint.safetensors, ema.safetensors,
//!                        optimizer.bin, state.json and manifest.json (size + CRC-32 of each)
//! R/.epoch_0008.partial/ an epoch being written; never read, removed by the next run
//! ```
//!
//! An epoch is written completely (each file flushed to disk) into its `.partial` folder, then
//! committed by one `rename` to `epoch_NNNN` and a flush of the run folder; only then is the
//! previous epoch removed. So at any instant the newest `epoch_NNNN` is complete, and its
//! manifest lets every reader verify that (a file truncated or altered afterwards is named).
//! Every filesystem step of a commit goes through [`Faults`], which tests use to fail each
//! step in turn.
use anyhow::{anyhow, bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

pub const CONFIG: &str = "config.toml";
pub const SETTINGS: &str = "run.json";
pub const METRICS: &str = "metrics.jsonl";
pub const CHECKPOINT: &str = "checkpoint.safetensors";
pub const EMA: &str = "ema.safetensors";
pub const OPTIMIZER: &str = "optimizer.bin";
pub const STATE: &str = "state.json";
const MANIFEST: &str = "manifest.json";

/// Fault injection (tests): counts the filesystem steps of a run folder, its creation
/// (`run.json`, `config.toml`), every metric append and the metric flush, the truncation of
/// the metric log, the removal of stale partials and every step of a commit, and fails the
/// `fail_at`-th one. A failed write leaves what a kill at that point would (no file, a torn
/// one, or one renamed into place whose folder was not flushed: done, but reported failed).
/// Clones share one count, so that `ablate` counts across the runs of a study.
#[derive(Debug, Default, Clone)]
pub struct Faults(Option<std::sync::Arc<FaultPlan>>);

#[derive(Debug)]
pub struct FaultPlan {
    fail_at: Option<usize>,
    steps: std::sync::Mutex<Vec<String>>,
}

impl Faults {
    /// No injection, no counting.
    pub fn none() -> Self {
        Self(None)
    }

    /// Counts every step and fails step `n` (0-based).
    pub fn at(n: usize) -> Self {
        Self(Some(std::sync::Arc::new(FaultPlan { fail_at: Some(n), steps: Default::default() })))
    }

    /// Counts and names every step, fails none.
    pub fn counting() -> Self {
        Self(Some(std::sync::Arc::new(FaultPlan { fail_at: None, steps: Default::default() })))
    }

    /// The steps taken so far, by name (the failed one included).
    pub fn steps(&self) -> Vec<String> {
        self.0.as_ref().map(|p| p.steps.lock().unwrap_or_else(|e| e.into_inner()).clone()).unwrap_or_default()
    }

    pub fn step(&self, what: &str) -> std::io::Result<()> {
        let Some(plan) = &self.0 else { return Ok(()) };
        let mut steps = plan.steps.lock().unwrap_or_else(|e| e.into_inner());
        let n = steps.len();
        steps.push(what.to_string());
        if plan.fail_at == Some(n) {
            return Err(std::io::Error::other(format!("injected fault at step {n} ({what})")));
        }
        Ok(())
    }
}

fn sync_dir(dir: &Path) -> std::io::Result<()> {
    // Flushing a directory makes a rename in it durable (POSIX); other systems need not.
    #[cfg(unix)]
    std::fs::File::open(dir)?.sync_all()?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Writes `bytes` to `path` and flushes it, in three faultable steps (create, second half,
/// flush), so a failure can leave no file, a torn file or an unflushed one.
/// The last component of `path`, for step names.
fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default()
}

fn write_file(path: &Path, bytes: &[u8], faults: &Faults) -> Result<()> {
    let name = file_name(path);
    let io = |e: std::io::Error| anyhow!("cannot write {}: {e}", path.display());
    faults.step(&format!("create {name}")).map_err(io)?;
    let mut f = std::fs::File::create(path).map_err(io)?;
    let half = bytes.len() / 2;
    f.write_all(&bytes[..half]).map_err(io)?;
    faults.step(&format!("write the rest of {name}")).map_err(io)?;
    f.write_all(&bytes[half..]).map_err(io)?;
    faults.step(&format!("flush {name}")).map_err(io)?;
    f.sync_all().map_err(io)
}

/// A small file replaced atomically (temporary file, flush, rename, flush of the folder).
pub fn replace_file(path: &Path, bytes: &[u8]) -> Result<()> {
    replace_file_with(path, bytes, &Faults::none())
}

/// [`replace_file`] with its five steps (three of the write, the rename, the folder's flush)
/// counted by `faults`.
pub fn replace_file_with(path: &Path, bytes: &[u8], faults: &Faults) -> Result<()> {
    let tmp = path.with_extension("tmp");
    write_file(&tmp, bytes, faults)?;
    let name = file_name(path);
    let moved = || format!("cannot move {} into place", path.display());
    faults.step(&format!("rename {name} into place")).with_context(moved)?;
    std::fs::rename(&tmp, path).with_context(moved)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        let flush = || format!("cannot flush {}", dir.display());
        faults.step(&format!("flush the folder of {name}")).with_context(flush)?;
        sync_dir(dir).with_context(flush)?;
    }
    Ok(())
}

#[derive(serde::Serialize, serde::Deserialize)]
struct ManifestFile {
    name: String,
    bytes: u64,
    crc32: u32,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Manifest {
    epoch: usize,
    files: Vec<ManifestFile>,
}

pub fn epoch_dir_name(epoch: usize) -> String {
    format!("epoch_{epoch:04}")
}

fn parse_epoch_dir(name: &str) -> Option<usize> {
    let digits = name.strip_prefix("epoch_")?;
    (!digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit())).then(|| digits.parse().ok())?
}

fn is_partial(name: &str) -> bool {
    name.starts_with(".epoch_") && name.ends_with(".partial")
}

/// What a folder given as `--out` holds.
#[derive(Debug, PartialEq)]
pub enum Existing {
    /// Absent or empty.
    Fresh,
    /// A run of ours (it has `config.toml`), with its newest committed epoch if any.
    Run { latest: Option<usize> },
    /// A run whose creation was cut short: only our own files, no `config.toml` yet (it is
    /// written last, so its presence marks a created run). Nothing in it has value; `train`
    /// removes it and starts the run.
    Unborn,
    /// Something else: the names that are not a run's.
    Foreign(Vec<String>),
}

/// A run folder.
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: &Path) -> Self {
        Self { root: root.to_path_buf() }
    }

    fn names(&self) -> Result<Vec<String>> {
        let mut v = Vec::new();
        for e in std::fs::read_dir(&self.root).with_context(|| format!("cannot list {}", self.root.display()))? {
            v.push(e.with_context(|| format!("cannot list {}", self.root.display()))?.file_name().to_string_lossy().to_string());
        }
        v.sort();
        Ok(v)
    }

    fn ours(name: &str) -> bool {
        [CONFIG, SETTINGS, METRICS, LOCK, "config.tmp", "run.tmp", "metrics.tmp"].contains(&name)
            || parse_epoch_dir(name).is_some()
            || is_partial(name)
    }

    pub fn inspect(&self) -> Result<Existing> {
        if !self.root.exists() {
            return Ok(Existing::Fresh);
        }
        if !self.root.is_dir() {
            bail!("{} is a file, not a run folder", self.root.display());
        }
        let names = self.names()?;
        if names.is_empty() {
            return Ok(Existing::Fresh);
        }
        let foreign: Vec<String> = names.iter().filter(|n| !Self::ours(n)).cloned().collect();
        if !foreign.is_empty() {
            return Ok(Existing::Foreign(foreign));
        }
        if !names.iter().any(|n| n == CONFIG) {
            // Committed epochs without a config are no creation cut short: refuse to guess.
            if names.iter().any(|n| parse_epoch_dir(n).is_some()) {
                return Ok(Existing::Foreign(names));
            }
            return Ok(Existing::Unborn);
        }
        Ok(Existing::Run { latest: self.committed()?.last().copied() })
    }

    /// Committed epochs, oldest first.
    pub fn committed(&self) -> Result<Vec<usize>> {
        let mut v: Vec<usize> = self.names()?.iter().filter_map(|n| parse_epoch_dir(n)).collect();
        v.sort_unstable();
        Ok(v)
    }

    pub fn epoch_dir(&self, epoch: usize) -> PathBuf {
        self.root.join(epoch_dir_name(epoch))
    }

    /// The newest committed epoch, its files checked against its manifest.
    pub fn latest(&self) -> Result<Option<(usize, PathBuf)>> {
        let committed = self.committed()?;
        let Some(&epoch) = committed.last() else { return Ok(None) };
        let dir = self.epoch_dir(epoch);
        if let Err(e) = verify(&dir, epoch) {
            let hint = match committed.len() {
                1 => String::new(),
                n => format!("; remove it to fall back to {}", epoch_dir_name(committed[n - 2])),
            };
            return Err(e.context(format!("{} is damaged{hint}", dir.display())));
        }
        Ok(Some((epoch, dir)))
    }

    /// Removes what an interrupted commit left (`.epoch_*.partial`, `*.tmp`).
    pub fn clean_partials(&self, faults: &Faults) -> Result<()> {
        for n in self.names()?.into_iter().filter(|n| is_partial(n) || n.ends_with(".tmp")) {
            let p = self.root.join(&n);
            faults.step(&format!("remove the stale {n}")).with_context(|| format!("cannot remove the unfinished {}", p.display()))?;
            if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) }
                .with_context(|| format!("cannot remove the unfinished {}", p.display()))?;
        }
        Ok(())
    }

    /// Removes every file of a run (and nothing else: a folder holding other files is refused
    /// before this is called).
    pub fn clear(&self) -> Result<()> {
        // The lock stays: the process clearing the folder holds it.
        for n in self.names()?.into_iter().filter(|n| Self::ours(n) && n != LOCK) {
            let p = self.root.join(&n);
            if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) }
                .with_context(|| format!("cannot remove {}", p.display()))?;
        }
        Ok(())
    }

    /// Commits `epoch`: `files` written into `.epoch_NNNN.partial/` with a manifest, renamed
    /// to `epoch_NNNN`, the run folder flushed, then older epochs removed.
    pub fn commit(&self, epoch: usize, files: &[(&str, &[u8])], faults: &Faults) -> Result<PathBuf> {
        let partial = self.root.join(format!(".{}.partial", epoch_dir_name(epoch)));
        let done = self.epoch_dir(epoch);
        if done.exists() {
            bail!("{} already exists: an epoch is never committed twice", done.display());
        }
        let io = |what: &str, p: &Path| format!("cannot {what} {}", p.display());
        if partial.exists() {
            faults.step("remove a stale partial epoch").with_context(|| io("remove", &partial))?;
            std::fs::remove_dir_all(&partial).with_context(|| io("remove", &partial))?;
        }
        faults.step("create the epoch folder").with_context(|| io("create", &partial))?;
        std::fs::create_dir(&partial).with_context(|| io("create", &partial))?;
        let mut manifest = Manifest { epoch, files: Vec::new() };
        for (name, bytes) in files {
            write_file(&partial.join(name), bytes, faults)?;
            manifest.files.push(ManifestFile { name: name.to_string(), bytes: bytes.len() as u64, crc32: crc32fast::hash(bytes) });
        }
        write_file(&partial.join(MANIFEST), serde_json::to_string_pretty(&manifest)?.as_bytes(), faults)?;
        faults.step("flush the epoch folder").with_context(|| io("flush", &partial))?;
        sync_dir(&partial).with_context(|| io("flush", &partial))?;
        faults.step("rename the epoch folder").with_context(|| io("commit", &done))?;
        std::fs::rename(&partial, &done).with_context(|| io("commit", &done))?;
        faults.step("flush the run folder").with_context(|| io("flush", &self.root))?;
        sync_dir(&self.root).with_context(|| io("flush", &self.root))?;
        for old in self.committed()?.into_iter().filter(|&e| e < epoch) {
            let p = self.epoch_dir(old);
            faults.step("remove the previous epoch").with_context(|| io("remove", &p))?;
            std::fs::remove_dir_all(&p).with_context(|| io("remove", &p))?;
        }
        Ok(done)
    }
}

/// Checks every file of a committed epoch against its manifest.
fn verify(dir: &Path, epoch: usize) -> Result<()> {
    let path = dir.join(MANIFEST);
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let m: Manifest = serde_json::from_str(&text).with_context(|| format!("{} is not a valid manifest", path.display()))?;
    if m.epoch != epoch {
        bail!("{} records epoch {}, the folder is epoch {epoch}", path.display(), m.epoch);
    }
    for f in &m.files {
        if f.name.contains('/') || f.name.contains('\\') || f.name.starts_with('.') {
            bail!("{} names a file outside its folder: {}", path.display(), f.name);
        }
        let p = dir.join(&f.name);
        let bytes = std::fs::read(&p).with_context(|| format!("cannot read {}", p.display()))?;
        if bytes.len() as u64 != f.bytes {
            bail!("{}: {} bytes, the manifest records {}", p.display(), bytes.len(), f.bytes);
        }
        let crc = crc32fast::hash(&bytes);
        if crc != f.crc32 {
            bail!("{}: checksum {crc:08x}, the manifest records {:08x}", p.display(), f.crc32);
        }
    }
    Ok(())
}

/// The files of a run's newest committed epoch: `(config, epoch folder)`. For `eval --run`,
/// `export --run` and `check-engine --run`.
pub fn latest_epoch(run: &Path) -> Result<(PathBuf, PathBuf)> {
    let config = run.join(CONFIG);
    if !config.is_file() {
        bail!("{} is not a training run (no {CONFIG})", run.display());
    }
    match RunDir::new(run).latest()? {
        Some((_, dir)) => Ok((config, dir)),
        None => bail!("{} has no finished epoch yet", run.display()),
    }
}

/// Keeps the metric lines up to `iteration` (what the last commit covers) and drops the rest,
/// a torn last line included.
pub fn truncate_metrics(path: &Path, iteration: usize, faults: &Faults) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l).ok().and_then(|v| v.get("iter")?.as_u64()).is_some_and(|i| i as usize <= iteration)
        })
        .collect();
    if kept.len() == text.lines().count() {
        return Ok(());
    }
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    replace_file_with(path, out.as_bytes(), faults)
}

/// The lock file of a run folder, held (`flock`) by the one `train` process writing it.
pub const LOCK: &str = "lock";

/// The exclusive hold of a run folder: a second `train` (or `ablate`) on the same folder is
/// refused while this lives. The operating system releases the lock when its holder dies
/// however it dies, so a stale lock file left by a killed process is taken over as it is,
/// with no guess about whether its process still runs. The file records the holder's PID for
/// the refusal's message.
#[derive(Debug)]
pub struct RunLock {
    _file: std::fs::File,
}

impl RunLock {
    pub fn take(root: &Path) -> Result<Self> {
        let path = root.join(LOCK);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open the lock {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = holder.trim();
                bail!(
                    "{} is in use by another bdc-occ process{}; wait for it to finish or choose another --out",
                    root.display(),
                    if holder.is_empty() { String::new() } else { format!(" (pid {holder})") }
                );
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(anyhow!("cannot lock {}: {e}", path.display())),
        }
        use std::io::Seek;
        file.set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| write!(file, "{}", std::process::id()))
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(Self { _file: file })
    }
}
