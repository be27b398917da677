//! Where a frame's memory peak is: counts the live heap bytes of one whole frame of a deploy
//! file and prints the call stack at the moment the live set reached its maximum.
//! `cargo run --release -p bdc-occ --example frame_memory -- model.bdc`
//!
//! The peak RSS a user sees (`bdc-occ bench-peak engine`) is this live set plus what the
//! allocator keeps; this tells the two apart and says which buffers make the live set.
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// The live set when the stack below was taken; a new one is taken each time the peak grows
/// by `STEP` (taking one on every byte would be far too slow).
static NOTED: AtomicUsize = AtomicUsize::new(0);
const STEP: usize = 1 << 20;
static STACK: Mutex<String> = Mutex::new(String::new());
static TRACE: Mutex<Vec<(usize, isize)>> = Mutex::new(Vec::new());
static TRACING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
fn trace(p: *mut u8, size: isize) {
    if TRACING.load(Ordering::Relaxed) && size.unsigned_abs() >= 1 << 18 && !INSIDE.with(|i| i.replace(true)) {
        if let Ok(mut t) = TRACE.lock() {
            t.push((p as usize, size));
        }
        INSIDE.with(|i| i.set(false));
    }
}

thread_local! {
    static INSIDE: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded unchanged to the system allocator.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            trace(p, layout.size() as isize);
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
            if live > NOTED.load(Ordering::Relaxed) + STEP && !INSIDE.with(|i| i.replace(true)) {
                NOTED.store(live, Ordering::Relaxed);
                let bt = std::backtrace::Backtrace::force_capture();
                let text =
                    format!("live {:.1} MiB after a {:.1} MiB allocation\n{bt}", live as f64 / 1048576.0, layout.size() as f64 / 1048576.0);
                if let Ok(mut s) = STACK.lock() {
                    *s = text;
                }
                INSIDE.with(|i| i.set(false));
            }
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        trace(p, -(layout.size() as isize));
        // SAFETY: `p` came from `alloc` with this layout.
        unsafe { System.dealloc(p, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn mib(b: usize) -> f64 {
    b as f64 / 1048576.0
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let model = args.get(1).map_or("model.bdc", |s| s);
    let bytes = std::fs::read(model)?;
    let d = bdc_occ::deploy::Deployed::from_bytes(&bytes)?;
    drop(bytes);
    let network = LIVE.load(Ordering::Relaxed);
    let [h, w] = d.network.input_size;
    let plan = d.plan(&bdc_occ::bench::rig(1, [h, w]))?;
    let loaded = LIVE.load(Ordering::Relaxed);
    let imgs: Vec<f32> = (0..6 * 3 * h * w).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    PEAK.store(LIVE.load(Ordering::Relaxed), Ordering::Relaxed);
    NOTED.store(LIVE.load(Ordering::Relaxed), Ordering::Relaxed);
    TRACE.lock().unwrap().reserve(1 << 20);
    TRACING.store(true, Ordering::Relaxed);
    d.run(bdc_engine::Isa::current(), &imgs, &plan)?;
    TRACING.store(false, Ordering::Relaxed);
    if let Some(path) = args.get(2) {
        let t = TRACE.lock().unwrap();
        std::fs::write(path, t.iter().map(|(p, s)| format!("{p} {s}\n")).collect::<String>())?;
    }
    println!("network {:.1} MiB, pooling plan {:.1} MiB, input {:.1} MiB", mib(network), mib(loaded - network), mib(imgs.len() * 4));
    println!(
        "frame's live peak: {:.1} MiB (RSS high-water mark {:.1} MiB)",
        mib(PEAK.load(Ordering::Relaxed)),
        bdc_occ::bench::peak_rss_mib()
    );
    println!("{}", STACK.lock().map(|s| s.clone()).unwrap_or_default());
    Ok(())
}
