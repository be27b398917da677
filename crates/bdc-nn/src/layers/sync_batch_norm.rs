//! Batch norm synchronised across the CPU replicas of one data-parallel step (PyTorch's
//! `SyncBatchNorm`), so that `--devices cpu:2 --batch 1` trains what `--batch 2` trains.
//!
//! Why: without it each replica normalises with the statistics of its own samples, and the
//! BEV encoder's deepest maps are 5 × 5, so one sample gives 25 values per channel (on the
//! demo, per-replica batch norm trained 4.0 held-out mIoU below one net of batch 2:
//! BENCHMARKS.md, "Training throughput").
//!
//! A [`SyncGroup`] is entered by every replica's thread for the step ([`in_sync_group`]).
//! Every batch norm then sums per-channel statistics with its peers (the fused batch norm of
//! `channel_ops`): the forward Σx and Σx² in one rendezvous, the backward Σdy and Σdy·x̂, and
//! `dx = γ/σ · (dy − Σdy/N − x̂·Σdy·x̂/N)` with N over all replicas: the gradient of the whole
//! batch's loss. The replicas run the same graph, so their k-th batch norms (and the k-th
//! backward steps) meet; sums are taken in rank order in f64, so runs are deterministic.
use std::cell::RefCell;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// How long a replica waits for its peers at one batch norm before giving up: a peer that
/// failed or panicked never arrives.
const PEER_TIMEOUT: Duration = Duration::from_secs(600);

/// The rendezvous of `ranks` replicas: each contributes a vector, all get the sum.
#[derive(Debug)]
pub struct SyncGroup {
    state: Mutex<Round>,
    turned: Condvar,
}

#[derive(Debug, Default)]
struct Round {
    generation: u64,
    contributions: Vec<Option<Vec<f64>>>,
    result: Arc<Vec<f64>>,
}

impl SyncGroup {
    pub fn new(ranks: usize) -> Arc<Self> {
        Arc::new(Self { state: Mutex::new(Round { contributions: vec![None; ranks], ..Default::default() }), turned: Condvar::new() })
    }

    /// The element-wise sum over the ranks of `local`, summed in rank order.
    ///
    /// # Panics
    /// When a peer has not arrived within `PEER_TIMEOUT` (it stopped on an error); the
    /// training step reports the panic as a failed replica.
    pub fn all_sum(&self, rank: usize, local: Vec<f64>) -> Arc<Vec<f64>> {
        let mut round = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let generation = round.generation;
        round.contributions[rank] = Some(local);
        if round.contributions.iter().all(Option::is_some) {
            let parts: Vec<Vec<f64>> = round.contributions.iter_mut().map(|c| c.take().unwrap_or_default()).collect();
            let mut sum = parts[0].clone();
            for part in &parts[1..] {
                for (s, v) in sum.iter_mut().zip(part) {
                    *s += v;
                }
            }
            round.result = Arc::new(sum);
            round.generation += 1;
            self.turned.notify_all();
            return round.result.clone();
        }
        while round.generation == generation {
            let (next, timeout) = self.turned.wait_timeout(round, PEER_TIMEOUT).unwrap_or_else(|e| e.into_inner());
            round = next;
            if timeout.timed_out() && round.generation == generation {
                panic!("batch norm: a data-parallel peer of replica {rank} did not arrive (it stopped on an error)");
            }
        }
        round.result.clone()
    }
}

/// A replica's membership: the group and its rank.
#[derive(Debug, Clone)]
pub struct SyncHandle {
    pub group: Arc<SyncGroup>,
    pub rank: usize,
}

thread_local! {
    static MEMBERSHIP: RefCell<Option<SyncHandle>> = const { RefCell::new(None) };
}

/// Runs `f` with this thread's batch norms synchronised in `group` as `rank` (forward and
/// backward both belong inside `f`).
pub fn in_sync_group<R>(group: &Arc<SyncGroup>, rank: usize, f: impl FnOnce() -> R) -> R {
    struct Leave;
    impl Drop for Leave {
        fn drop(&mut self) {
            MEMBERSHIP.with(|m| *m.borrow_mut() = None);
        }
    }
    MEMBERSHIP.with(|m| *m.borrow_mut() = Some(SyncHandle { group: group.clone(), rank }));
    let _leave = Leave;
    f()
}

/// This thread's membership, if it is in a group.
pub fn current() -> Option<SyncHandle> {
    MEMBERSHIP.with(|m| m.borrow().clone())
}
