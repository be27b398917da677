//! The `bdc-occ` command: parses the command line and dispatches to [`bdc_occ::cli`].
use bdc_occ::cli::*;
use clap::{Parser, Subcommand};

/// mimalloc rather than the system allocator: the training step's many short-lived tensors
/// (BENCHMARKS.md, "The demo's step, profiled"); an engine-only command's large blocks go to
/// the system allocator (`bdc_occ::alloc`, `run`).
#[global_allocator]
static ALLOCATOR: bdc_occ::alloc::Hybrid = bdc_occ::alloc::Hybrid;

/// `mi_option_purge_delay` in the vendored mimalloc v3 header (libmimalloc-sys 0.1.49,
/// `c_src/mimalloc/v3/include/mimalloc.h`; the crate's own constants are v2's and lack it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Freed memory stays with the process instead of going back to the OS 10 ms later: a
/// training step frees and reallocates the same large buffers every iteration, and each
/// return made the kernel zero fresh (huge) pages on the next touch, 6 % of the demo's step
/// (BENCHMARKS.md, "The demo now"). The resident size stays at the step's peak, which it
/// reaches every step anyway.
fn keep_freed_memory() {
    // SAFETY: mimalloc's documented option setter, called once before any thread starts.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

#[derive(Parser)]
#[command(name = "bdc-occ", version, about = "BDC-Occ: binarized 3D occupancy — train, evaluate, reproduce, deploy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    CheckFixtures(CheckFixturesArgs),
    Keys(KeysArgs),
    Cost(CostArgs),
    Load(LoadArgs),
    Synth(SynthArgs),
    DataInfo(DataInfoArgs),
    Train(TrainArgs),
    Eval(EvalArgs),
    Score(ScoreArgs),
    Viz(VizArgs),
    Export(ExportArgs),
    DecodeDet(DecodeDetArgs),
    Infer(InferArgs),
    CheckEngine(CheckEngineArgs),
    Bench(BenchArgs),
    #[command(hide = true)]
    BenchPeak(BenchPeakArgs),
    Demo(DemoArgs),
    Ablate(AblateArgs),
}

fn main() {
    keep_freed_memory();
    // Errors are reported as a message with its causes, never as a panic or a backtrace.
    bdc_occ::panics::install_hook();
    if let Err(e) = run() {
        // Written without `eprintln!`, which panics when standard error cannot be written.
        let _ = std::io::Write::write_fmt(&mut std::io::stderr(), format_args!("error: {e:#}\n"));
        std::process::exit(1);
    }
}

fn run() -> anyhow::Result<()> {
    let command = Cli::parse().command;
    // Before any large block: the commands that run only the engine keep their frame's peak
    // memory near its live set (`bdc_occ::alloc`); the training commands keep mimalloc's.
    let engine_only = match &command {
        Command::Infer(_) | Command::Bench(_) | Command::CheckEngine(_) | Command::Export(_) => true,
        Command::BenchPeak(a) => a.what == "engine",
        _ => false,
    };
    if engine_only {
        bdc_occ::alloc::large_blocks_to_system();
    }
    bdc_occ::outputs::check_env_threads()?;
    bdc_engine::Isa::from_env().map_err(|e| anyhow::anyhow!(e))?;
    match command {
        Command::CheckFixtures(a) => a.run(),
        Command::Keys(a) => a.run(),
        Command::Cost(a) => a.run(),
        Command::Load(a) => a.run(),
        Command::Synth(a) => a.run(),
        Command::DataInfo(a) => a.run(),
        Command::Train(a) => a.run(),
        Command::Eval(a) => a.run(),
        Command::Score(a) => a.run(),
        Command::Viz(a) => a.run(),
        Command::Export(a) => a.run(),
        Command::DecodeDet(a) => a.run(),
        Command::Infer(a) => a.run(),
        Command::CheckEngine(a) => a.run(),
        Command::Bench(a) => a.run(),
        Command::BenchPeak(a) => a.run(),
        Command::Demo(a) => a.run(),
        Command::Ablate(a) => a.run(),
    }
}
