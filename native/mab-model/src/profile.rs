//! Wall time per step of the fused network passes, for the speed benches (bench/speed): off
//! unless [`enable`]d, when each pass's sections add their time and matmul FLOP to a table
//! that [`take`] empties. Off, a section costs one relaxed atomic load.
//!
//! At two threads or more, inference runs its groups of windows in parallel (each a pass of
//! its own, `network/fused.rs`), so a fill's sections add up the time of every thread: they
//! are thread-milliseconds, and together they can exceed the call.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static ON: AtomicBool = AtomicBool::new(false);
static TABLE: Mutex<Vec<Entry>> = Mutex::new(Vec::new());

/// One section's totals since the last [`take`].
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    pub name: &'static str,
    pub seconds: f64,
    /// Matmul floating-point operations (2 per multiply-add); 0 for sections without products.
    pub flop: f64,
    pub calls: usize,
}

/// Switches the collection on or off (for the whole process).
pub fn enable(on: bool) {
    ON.store(on, Ordering::Relaxed);
}

/// The sections' totals, in the order first met, and an empty table.
pub fn take() -> Vec<Entry> {
    TABLE
        .lock()
        .map(|mut t| std::mem::take(&mut *t))
        .unwrap_or_default()
}

/// Times consecutive sections of one pass: each [`Marks::mark`] closes the section that began
/// at the previous mark (or at [`Marks::start`]).
pub(crate) struct Marks {
    last: Option<Instant>,
}

impl Marks {
    pub(crate) fn start() -> Marks {
        Marks {
            last: ON.load(Ordering::Relaxed).then(Instant::now),
        }
    }

    pub(crate) fn mark(&mut self, name: &'static str, flop: f64) {
        let Some(last) = self.last else { return };
        let now = Instant::now();
        let seconds = (now - last).as_secs_f64();
        self.last = Some(now);
        if let Ok(mut t) = TABLE.lock() {
            match t.iter_mut().find(|e| e.name == name) {
                Some(e) => {
                    e.seconds += seconds;
                    e.flop += flop;
                    e.calls += 1;
                }
                None => t.push(Entry {
                    name,
                    seconds,
                    flop,
                    calls: 1,
                }),
            }
        }
    }
}
