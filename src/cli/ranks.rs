//! The ranks a command runs on: MPI's when furrow is built with the `mpi` feature and started
//! by a launcher (`mpirun`, `mpiexec`, `srun`), else one process alone.

use furrow::train::dist::{Alone, Collective};

/// The ranks of this process's job ([`Alone`] without MPI).
pub fn comm() -> &'static dyn Collective {
    #[cfg(feature = "mpi")]
    if let Some(w) = super::mpi::world() {
        return w;
    }
    &Alone
}

/// Whether this process writes the run's files and prints its progress (rank 0).
pub fn is_root() -> bool {
    comm().rank() == 0
}

/// Sets the longest wait of one collective operation before the job is stopped.
#[cfg(feature = "mpi")]
pub fn set_timeout(secs: u64) {
    if let Some(w) = super::mpi::world() {
        w.set_timeout(std::time::Duration::from_secs(secs));
    }
}

/// After a rank's error: with other ranks in the job, prints it and aborts the whole job (the
/// others may be waiting for this rank in a collective); alone, returns.
pub fn fail(_msg: &str) {
    #[cfg(feature = "mpi")]
    if let Some(w) = super::mpi::world() {
        if w.size() > 1 {
            w.abort_with(&format!("error: {_msg}"), 1);
        }
    }
}
