//! The `bdc-occ` command.
use anyhow::{Context, Result};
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
    /// Print the state-dict keys (and shapes) that a module description expects, in the order
    /// the authors' code declares them. Takes a fixture-style JSON (`family`, `kind`, `args`).
    Keys {
        /// A JSON file describing one module.
        description: PathBuf,
    },
    /// Params and OPs of a network config per part, in the paper's convention (mmcv: float
    /// modules only, binary convs and loose parameters not counted — this reproduces Table 1)
    /// and the true one (float + binary MACs/64, float + binary params/32).
    Cost {
        /// A network config, e.g. configs/bdc-t.toml.
        #[arg(long)]
        config: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Load a checkpoint (mmcv `.pth` with meta/optimizer, EMA `.pth`, plain state dict, or our
    /// safetensors) into a config's network and report what was loaded. Strict by default: a
    /// missing, unexpected or mis-shaped key is an error naming the key (and both shapes).
    Load {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        checkpoint: PathBuf,
        /// Load only the keys whose names and shapes match, and list what was skipped.
        #[arg(long)]
        matching_only: bool,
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
        Command::Keys { description } => {
            let text = std::fs::read_to_string(&description)
                .with_context(|| format!("cannot read {}", description.display()))?;
            let json: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not valid JSON", description.display()))?;
            let spec = bdc_nn::spec::ModuleSpec::from_json(&json)?;
            let module = bdc_nn::spec::DescribedModule::build(&spec, &bdc_nn::burn::tensor::Device::flex())?;
            for (key, shape) in module.keys() {
                println!("{key} {shape:?}");
            }
        }
        Command::Cost { config, json } => {
            let cfg = bdc_nn::net::NetConfig::from_file(&config)?;
            let report = bdc_occ::cost::report(&cfg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report.to_json())?);
            } else {
                print!("{}", report.table());
            }
        }
        Command::Load { config, checkpoint, matching_only } => {
            let cfg = bdc_nn::net::NetConfig::from_file(&config)?;
            let device = bdc_nn::burn::tensor::Device::flex();
            let net = bdc_nn::net::BevDetOcc::new(&cfg.model, &device)?;
            let sd = bdc_nn::state_dict::StateDict::from_file(&checkpoint)?;
            let mode = if matching_only { bdc_nn::state_dict::LoadMode::MatchingOnly } else { bdc_nn::state_dict::LoadMode::Strict };
            let (_, report) = bdc_nn::state_dict::load(net, &sd, mode, &device)
                .with_context(|| format!("loading {} into {}", checkpoint.display(), config.display()))?;
            println!("{}: {}", checkpoint.display(), report.summary());
            for (k, s) in &report.missing {
                println!("  missing    {k} {s:?}");
            }
            for (k, found, expected) in &report.mismatched {
                println!("  mismatched {k}: checkpoint {found:?}, model {expected:?}");
            }
            for k in &report.unexpected {
                println!("  unexpected {k}");
            }
        }
        Command::Demo => {
            eprintln!("`demo` is not built yet: it arrives with the training and evaluation issue (#5).");
            std::process::exit(2);
        }
    }
    Ok(())
}
