//! The `bdc-occ` command.
use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "bdc-occ", version, about = "BDC-Occ: binarized 3D occupancy — train, evaluate, reproduce, deploy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check our modules against golden fixtures made by the authors' PyTorch code: for every
    /// NAME.json + NAME.pth, build the module from the JSON, load the weights, run it and compare
    /// outputs (and, for gradient fixtures, every gradient and the BN running stats).
    /// Exit status 1 if any fixture fails.
    CheckFixtures {
        /// Fixture folders (or single fixture files).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
    },
    /// Synthesize a small world, train, evaluate and render (arrives with the training issue).
    Demo,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::CheckFixtures { dirs } => {
            let (_, failed, _) = bdc_occ::fixtures::check_all(&dirs, &mut std::io::stdout())?;
            if failed > 0 {
                std::process::exit(1);
            }
        }
        Command::Demo => {
            eprintln!("`demo` is not built yet: it arrives with the training and evaluation issue (#5).");
            std::process::exit(2);
        }
    }
    Ok(())
}
