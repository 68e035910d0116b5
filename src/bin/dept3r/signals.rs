//! SIGINT and SIGTERM for the long commands (`replay`, `train`): the first one asks the command
//! to stop at its next safe point, where it completes its outputs and the process exits with
//! 128 + the signal number (130, 143), as a shell reports a process ended by it. A second one
//! ends the process at once (exit 1), leaving what was on disk before.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;

pub struct Signals {
    /// Set by either signal: the command's stop request.
    pub any: Arc<AtomicBool>,
    term: Arc<AtomicBool>,
}

impl Signals {
    pub fn install() -> anyhow::Result<Self> {
        use signal_hook::consts::{SIGINT, SIGTERM};
        let any = Arc::new(AtomicBool::new(false));
        let term = Arc::new(AtomicBool::new(false));
        for sig in [SIGINT, SIGTERM] {
            // Registered first, so it sees the flag before this signal sets it.
            signal_hook::flag::register_conditional_shutdown(sig, 1, any.clone())
                .context("cannot install signal handlers")?;
            signal_hook::flag::register(sig, any.clone())
                .context("cannot install signal handlers")?;
        }
        signal_hook::flag::register(SIGTERM, term.clone())
            .context("cannot install signal handlers")?;
        Ok(Signals { any, term })
    }

    /// The signal that stopped the command, and the exit code for it.
    pub fn received(&self) -> (&'static str, i32) {
        if self.term.load(Ordering::Relaxed) {
            ("SIGTERM", 128 + signal_hook::consts::SIGTERM)
        } else {
            ("SIGINT", 128 + signal_hook::consts::SIGINT)
        }
    }
}
