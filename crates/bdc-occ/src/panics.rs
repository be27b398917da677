//! No panic reaches a user as a backtrace (house rule). The command installs a hook that
//! prints one line naming the internal fault; [`guard`] runs code whose panics become errors
//! (the hook stays silent while a guard is active, on every thread, since the engine's work
//! runs on rayon's threads too).
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};

static GUARDS: AtomicUsize = AtomicUsize::new(0);

/// Replaces the default hook (message, location and, with RUST_BACKTRACE, a backtrace) with
/// one line.
pub fn install_hook() {
    std::panic::set_hook(Box::new(|info| {
        if GUARDS.load(Ordering::SeqCst) > 0 {
            return;
        }
        let msg = message(info.payload());
        let at = info.location().map(|l| format!(" ({}:{})", l.file(), l.line())).unwrap_or_default();
        // A failed write here must not panic again (a panic in the hook aborts the process).
        let _ = writeln!(
            std::io::stderr(),
            "error: internal fault: {msg}{at}; this is a bug of bdc-occ, please report it with the command that caused it"
        );
    }));
}

fn message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Runs `f`; a panic inside becomes `Err(message)` and prints nothing.
pub fn guard<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    GUARDS.fetch_add(1, Ordering::SeqCst);
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| message(&*p));
    GUARDS.fetch_sub(1, Ordering::SeqCst);
    r
}
