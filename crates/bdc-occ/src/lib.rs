//! Library side of the `bdc-occ` command, so that tests can call what the subcommands do.
pub mod ablate;
pub mod bench;
pub mod cli;
pub mod cost;
pub mod demo;
pub mod deploy;
pub mod devices;
pub mod eval;
pub mod fixtures;
pub mod fixtures4d;
pub mod init;
pub mod lower;
pub mod outputs;
pub mod panics;
pub mod render;
pub mod run_dir;
pub mod train;
