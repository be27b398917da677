//! `bench --full`'s 4D part alone: the whole BDC-T-4D at 6 × 256 × 704 (random weights), the
//! training graph against the engine's three-frame forward and one video-stream step.
//! `cargo run --release -p bdc-occ --example bench_4d -- [threads]`
fn main() -> anyhow::Result<()> {
    let threads: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let records = pool.install(|| bdc_occ::bench::bench_4d(&configs, threads))?;
    print!("{}", bdc_occ::bench::table(&records));
    Ok(())
}
