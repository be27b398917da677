//! The command's console output as fallible writes. `println!` panics when standard output
//! cannot be written (a full disk behind a redirect, a closed pipe such as `| head`), and a
//! panic mid-training is no clear error (issue 23: injected `ENOSPC` aborted `train`). Every
//! line goes through here instead, so that a failed write ends the command with
//! `error: cannot write to standard output: …` while the run folder keeps its last committed
//! epoch (a commit is atomic whatever stops the process; `run_dir`).
use std::fmt::Arguments;
use std::io::Write;

/// Writes `args` and a newline to standard output.
pub fn line(args: Arguments<'_>) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_fmt(args)
        .and_then(|_| out.write_all(b"\n"))
        .and_then(|_| out.flush())
        .map_err(|e| anyhow::anyhow!("cannot write to standard output: {e}"))
}

/// Writes `args` to standard output, no newline added.
pub fn text(args: Arguments<'_>) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_fmt(args).and_then(|_| out.flush()).map_err(|e| anyhow::anyhow!("cannot write to standard output: {e}"))
}

/// Writes a warning line to standard error.
pub fn warn(args: Arguments<'_>) -> anyhow::Result<()> {
    let mut err = std::io::stderr().lock();
    err.write_fmt(args).and_then(|_| err.write_all(b"\n")).map_err(|e| anyhow::anyhow!("cannot write to standard error: {e}"))
}

/// `println!` that returns the write error from the enclosing function (which returns
/// `anyhow::Result`).
#[macro_export]
macro_rules! say {
    ($($t:tt)*) => { $crate::console::line(format_args!($($t)*))? };
}

/// `print!` that returns the write error.
#[macro_export]
macro_rules! say_text {
    ($($t:tt)*) => { $crate::console::text(format_args!($($t)*))? };
}

/// `eprintln!` that returns the write error.
#[macro_export]
macro_rules! warn_line {
    ($($t:tt)*) => { $crate::console::warn(format_args!($($t)*))? };
}
