//! Scratch folders for the integration tests, shared by every crate's tests through
//! `#[path = "../../../test-support/scratch.rs"] mod scratch;` (the crates have no common
//! test-support crate, and a copy per crate would drift).
//!
//! They live under cargo's temp folder for integration tests (`CARGO_TARGET_TMPDIR`, inside the
//! target folder, so `cargo clean` takes them), never in `/tmp`: a suite that left its worlds
//! and runs behind filled the CI machine's disk after a few runs.
#![allow(dead_code)] // each test binary uses its own part of it

use std::path::{Path, PathBuf};

/// A path for one test, absent at first (the commands under test refuse to write into an
/// existing folder), removed with whatever the test put there when the test ends — except when
/// the test fails, so that a failure can be looked at.
pub struct Scratch(PathBuf);

impl Scratch {
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for a look: {}", self.0.display());
            return;
        }
        let _ = std::fs::remove_dir_all(&self.0);
        let _ = std::fs::remove_file(&self.0);
    }
}

/// `<CARGO_TARGET_TMPDIR>/<test binary>-<pid>-<name>`; the process id keeps two runs apart.
pub fn scratch(name: &str) -> Scratch {
    let p = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{}-{}-{name}", env!("CARGO_CRATE_NAME"), std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    let _ = std::fs::remove_file(&p);
    Scratch(p)
}

/// For data that a test binary writes once and shares between its tests (held in a `static`,
/// which is never dropped): a fixed `<CARGO_TARGET_TMPDIR>/<test binary>-<name>`, emptied first,
/// so that it is replaced by the next run instead of piling up.
pub fn shared_scratch(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{}-shared-{name}", env!("CARGO_CRATE_NAME")));
    let _ = std::fs::remove_dir_all(&p);
    p
}
