//! Library side of the `bdc-occ` command, so that tests can call what the subcommands do.
pub mod cost;
pub mod eval;
pub mod fixtures;
pub mod train;
