//! A rayon pool per process: torch `DataLoader` workers are forked, and a forked child that
//! touched rayon's global pool would wait forever for threads that did not survive the fork.

use std::sync::{Arc, Mutex};

static POOL: Mutex<Option<(u32, Arc<rayon::ThreadPool>)>> = Mutex::new(None);

/// Runs `work` on this process's pool (made on first use, and again after a fork).
pub(crate) fn in_process_pool<T: Send>(work: impl FnOnce() -> T + Send) -> T {
    let pid = std::process::id();
    let pool = {
        let mut slot = POOL.lock().unwrap_or_else(|e| e.into_inner());
        match &*slot {
            Some((owner, pool)) if *owner == pid => Some(pool.clone()),
            _ => {
                let built = rayon::ThreadPoolBuilder::new().build().ok().map(Arc::new);
                *slot = built.clone().map(|p| (pid, p));
                built
            }
        }
    };
    match pool {
        Some(pool) => pool.install(work),
        None => work(),
    }
}
