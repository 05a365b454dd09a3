//! [`Collective`] on MPI (the `mpi` feature, rsmpi on the system's MPI library): the world
//! communicator's rank and size, sums by `MPI_Allreduce`, and a watchdog that stops the job
//! with a message when one collective waits longer than `--mpi-timeout` (a rank died or hangs).
//!
//! MPI starts only when a launcher started this process (its environment has one of
//! [`LAUNCHER_VARS`], or `FURROW_MPI=1`), so the same binary still runs alone.

use furrow::train::dist::Collective;
use mpi::collective::SystemOperation;
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::CommunicatorCollectives;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// Environment variables that MPI launchers set: Open MPI's mpirun, MPICH/Intel MPI's Hydra
/// (PMI), PMIx (Open MPI 5, Slurm's `srun --mpi=pmix`).
pub const LAUNCHER_VARS: [&str; 4] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMI_RANK", "PMIX_RANK"];

/// The default of `--mpi-timeout`, seconds: longer than any one wait of a healthy run at the
/// paper preset (a rank waits at most one episode's share and rank 0's checkpoint write).
pub const DEFAULT_TIMEOUT_S: u64 = 600;

static WORLD: OnceLock<World> = OnceLock::new();

/// The MPI job of this process (when MPI started).
pub fn world() -> Option<&'static World> {
    WORLD.get()
}

/// Keeps MPI initialised while alive; dropping it finalises MPI.
pub struct Guard(#[allow(dead_code)] mpi::environment::Universe);

/// Starts MPI when a launcher started this process; `Ok(None)` when not.
pub fn init() -> Result<Option<Guard>, String> {
    let launched = LAUNCHER_VARS.iter().any(|v| std::env::var_os(v).is_some())
        || std::env::var_os("FURROW_MPI").is_some_and(|v| v == "1");
    if !launched {
        return Ok(None);
    }
    // The command runs on a rayon worker and the watchdog may abort from its own thread.
    let (universe, level) = mpi::initialize_with_threading(mpi::Threading::Multiple)
        .ok_or("MPI was initialised twice")?;
    if level < mpi::Threading::Serialized {
        return Err(format!(
            "the MPI library gives thread level {level:?}; furrow calls MPI from a worker \
             thread and needs MPI_THREAD_SERIALIZED or better (docs/distributed.md)"
        ));
    }
    let w = universe.world();
    let watch = Arc::new(Watch {
        state: Mutex::new(Watched {
            current: None,
            timeout: Duration::from_secs(DEFAULT_TIMEOUT_S),
        }),
        wake: Condvar::new(),
    });
    let world = World {
        rank: w.rank() as usize,
        size: w.size() as usize,
        watch: watch.clone(),
        calls: AtomicUsize::new(0),
        fault: Fault::from_env()?,
    };
    let rank = world.rank;
    std::thread::Builder::new()
        .name("furrow-mpi-watchdog".into())
        .spawn(move || watchdog(&watch, rank))
        .map_err(|e| format!("starting the MPI watchdog thread: {e}"))?;
    WORLD
        .set(world)
        .map_err(|_| "MPI was initialised twice".to_string())?;
    Ok(Some(Guard(universe)))
}

/// One MPI job as seen from its rank.
pub struct World {
    rank: usize,
    size: usize,
    watch: Arc<Watch>,
    calls: AtomicUsize,
    fault: Option<Fault>,
}

struct Watch {
    state: Mutex<Watched>,
    wake: Condvar,
}

struct Watched {
    /// The collective in progress: when it started and what it is.
    current: Option<(Instant, String)>,
    timeout: Duration,
}

impl World {
    /// Sets the longest wait of one collective.
    pub fn set_timeout(&self, t: Duration) {
        if let Ok(mut s) = self.watch.state.lock() {
            s.timeout = t;
        }
        self.watch.wake.notify_all();
    }

    /// Prints `msg` (naming this rank) and aborts every rank of the job with `code`.
    pub fn abort_with(&self, msg: &str, code: i32) -> ! {
        eprintln!("rank {} of {}: {msg}", self.rank, self.size);
        SimpleCommunicator::world().abort(code)
    }

    /// Runs one collective under the watchdog.
    fn watched<R>(&self, what: &str, f: impl FnOnce() -> R) -> R {
        let n = self.calls.fetch_add(1, Ordering::Relaxed) + 1;
        if let Some(fault) = &self.fault {
            fault.maybe_strike(self.rank, n);
        }
        if let Ok(mut s) = self.watch.state.lock() {
            s.current = Some((Instant::now(), what.to_string()));
        }
        self.watch.wake.notify_all();
        let r = f();
        if let Ok(mut s) = self.watch.state.lock() {
            s.current = None;
        }
        r
    }
}

fn watchdog(watch: &Watch, rank: usize) {
    let Ok(mut s) = watch.state.lock() else {
        return;
    };
    loop {
        let wait = match &s.current {
            Some((t0, what)) => {
                let waited = t0.elapsed();
                if waited >= s.timeout {
                    let size = SimpleCommunicator::world().size();
                    eprintln!(
                        "rank {rank} of {size}: error: {what} waited {:.0} s for the other ranks \
                         (--mpi-timeout {}): a rank died or hangs. The job stops; `furrow train \
                         --resume RUN` continues from the last checkpoint",
                        waited.as_secs_f64(),
                        s.timeout.as_secs()
                    );
                    SimpleCommunicator::world().abort(3);
                }
                s.timeout - waited
            }
            None => Duration::from_secs(3600),
        };
        s = match watch.wake.wait_timeout(s, wait) {
            Ok((g, _)) => g,
            Err(_) => return,
        };
    }
}

impl Collective for World {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn sum_f32(&self, what: &str, buf: &mut [f32]) -> furrow::Result<()> {
        let send = buf.to_vec();
        self.watched(what, || {
            SimpleCommunicator::world().all_reduce_into(&send[..], buf, SystemOperation::sum())
        });
        Ok(())
    }
    fn sum_f64(&self, what: &str, buf: &mut [f64]) -> furrow::Result<()> {
        let send = buf.to_vec();
        self.watched(what, || {
            SimpleCommunicator::world().all_reduce_into(&send[..], buf, SystemOperation::sum())
        });
        Ok(())
    }
}

/// A fault injected for the tests (`FURROW_MPI_FAULT=RANK:CALL:hang|exit`): at its CALL-th
/// collective (from 1), rank RANK sleeps for ever or exits with status 9 without finalising.
struct Fault {
    rank: usize,
    call: usize,
    hang: bool,
}

impl Fault {
    fn from_env() -> Result<Option<Fault>, String> {
        let Ok(v) = std::env::var("FURROW_MPI_FAULT") else {
            return Ok(None);
        };
        let bad = || format!("FURROW_MPI_FAULT={v:?}: expected RANK:CALL:hang or RANK:CALL:exit");
        let f: Vec<&str> = v.split(':').collect();
        let [rank, call, what] = f[..] else {
            return Err(bad());
        };
        Ok(Some(Fault {
            rank: rank.parse().map_err(|_| bad())?,
            call: call.parse().map_err(|_| bad())?,
            hang: match what {
                "hang" => true,
                "exit" => false,
                _ => return Err(bad()),
            },
        }))
    }

    fn maybe_strike(&self, rank: usize, call: usize) {
        if rank != self.rank || call != self.call {
            return;
        }
        if self.hang {
            eprintln!("rank {rank}: FURROW_MPI_FAULT: hanging before collective {call}");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        eprintln!("rank {rank}: FURROW_MPI_FAULT: exiting before collective {call}");
        std::process::exit(9);
    }
}
