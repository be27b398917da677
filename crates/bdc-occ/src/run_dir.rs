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

/// Counts the filesystem steps of commits and fails the `fail_at`-th one (tests only): a
/// failed write leaves what a kill at that point would (a torn or missing file).
#[derive(Debug, Default, Clone)]
pub struct Faults {
    pub fail_at: Option<usize>,
    pub steps: usize,
}

impl Faults {
    fn step(&mut self, what: &str) -> std::io::Result<()> {
        let n = self.steps;
        self.steps += 1;
        if self.fail_at == Some(n) {
            return Err(std::io::Error::other(format!("injected fault at commit step {n} ({what})")));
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
fn write_file(path: &Path, bytes: &[u8], faults: &mut Faults) -> Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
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
    let tmp = path.with_extension("tmp");
    write_file(&tmp, bytes, &mut Faults::default())?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} into place", path.display()))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        sync_dir(dir).with_context(|| format!("cannot flush {}", dir.display()))?;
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
        [CONFIG, SETTINGS, METRICS, "config.tmp", "run.tmp", "metrics.tmp"].contains(&name)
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
        if !foreign.is_empty() || !names.iter().any(|n| n == CONFIG) {
            return Ok(Existing::Foreign(if foreign.is_empty() { names } else { foreign }));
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

    /// Removes what an interrupted commit left (`.epoch_*.partial`).
    pub fn clean_partials(&self) -> Result<()> {
        for n in self.names()?.into_iter().filter(|n| is_partial(n) || n.ends_with(".tmp")) {
            let p = self.root.join(&n);
            if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) }
                .with_context(|| format!("cannot remove the unfinished {}", p.display()))?;
        }
        Ok(())
    }

    /// Removes every file of a run (and nothing else: a folder holding other files is refused
    /// before this is called).
    pub fn clear(&self) -> Result<()> {
        for n in self.names()?.into_iter().filter(|n| Self::ours(n)) {
            let p = self.root.join(&n);
            if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) }
                .with_context(|| format!("cannot remove {}", p.display()))?;
        }
        Ok(())
    }

    /// Commits `epoch`: `files` written into `.epoch_NNNN.partial/` with a manifest, renamed
    /// to `epoch_NNNN`, the run folder flushed, then older epochs removed.
    pub fn commit(&self, epoch: usize, files: &[(&str, &[u8])], faults: &mut Faults) -> Result<PathBuf> {
        let partial = self.root.join(format!(".{}.partial", epoch_dir_name(epoch)));
        let done = self.epoch_dir(epoch);
        if done.exists() {
            bail!("{} already exists: an epoch is never committed twice", done.display());
        }
        if partial.exists() {
            std::fs::remove_dir_all(&partial).with_context(|| format!("cannot remove {}", partial.display()))?;
        }
        let io = |what: &str, p: &Path| format!("cannot {what} {}", p.display());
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
pub fn truncate_metrics(path: &Path, iteration: usize) -> Result<()> {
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
    replace_file(path, out.as_bytes())
}
