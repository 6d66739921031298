//! SIGINT and SIGTERM for the whole process, recorded where nothing else can clear them.
//!
//! iceoryx2's own handlers keep one "last signal" slot that a dozen signals share (SIGCONT,
//! SIGTSTP, SIGUSR1, SIGPROF, ... as well as SIGINT and SIGTERM) and that every reader
//! clears. systemd and GNU `timeout` send SIGCONT right after SIGTERM, which overwrote the
//! stop request in that slot: a role could run on for minutes after `timeout` had
//! stopped it. And they keep the other signals caught (Ctrl-Z does nothing, SIGQUIT dumps
//! no core, signal-based profilers stop working).
//!
//! So [`install`], once per process, lets iceoryx2 set up its handlers (they are set up
//! on first use, which would otherwise come later and replace ours), puts back what the
//! process had for every other signal, and gives SIGINT and SIGTERM a handler that
//! records the first of them in an atomic only [`reset`] clears, then calls the handler
//! it replaced when that was a function (a runtime's, e.g. tokio's, which chains in turn).
//! [`crate::Shutdown::on_signals`] reads [`received`].

use std::sync::Once;
use std::sync::atomic::{AtomicI32, AtomicUsize, Ordering};

use iceoryx2_bb_posix::signal::SignalHandler;

/// The signals that stop a process of ours.
pub const STOP_SIGNALS: [libc::c_int; 2] = [libc::SIGINT, libc::SIGTERM];

/// The first stop signal received since [`install`] or [`reset`] (0: none).
static RECEIVED: AtomicI32 = AtomicI32::new(0);

/// The handlers ours replaced, per entry of [`STOP_SIGNALS`]: the function's address
/// (0: none to call) and whether it takes `siginfo`.
static PREVIOUS: [AtomicUsize; 2] = [AtomicUsize::new(0), AtomicUsize::new(0)];
static PREVIOUS_SIGINFO: [AtomicUsize; 2] = [AtomicUsize::new(0), AtomicUsize::new(0)];

static INSTALL: Once = Once::new();

/// Every signal a process can catch (1 to 31; the real-time ones are nobody's here).
fn catchable() -> impl Iterator<Item = libc::c_int> {
    (1..32).filter(|&s| s != libc::SIGKILL && s != libc::SIGSTOP)
}

extern "C" fn on_stop_signal(
    signal: libc::c_int,
    info: *mut libc::siginfo_t,
    context: *mut libc::c_void,
) {
    // The first one wins and stays: a SIGCONT, or a second signal, changes nothing.
    let _ = RECEIVED.compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst);
    let Some(i) = STOP_SIGNALS.iter().position(|&s| s == signal) else {
        return;
    };
    let previous = PREVIOUS[i].load(Ordering::SeqCst);
    if previous == 0 {
        return;
    }
    // SAFETY: `previous` is the address of a handler the process had installed for this
    // signal, called with the arguments its kind takes, as the kernel would have.
    unsafe {
        if PREVIOUS_SIGINFO[i].load(Ordering::SeqCst) != 0 {
            let f: extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) =
                std::mem::transmute(previous);
            f(signal, info, context);
        } else {
            let f: extern "C" fn(libc::c_int) = std::mem::transmute(previous);
            f(signal);
        }
    }
}

/// Installs the stop handlers (once per process; later calls do nothing). See the module
/// documentation.
pub fn install() {
    INSTALL.call_once(|| {
        // SAFETY: sigaction with valid pointers to zeroed or read-back structs.
        unsafe {
            let mut before: Vec<(libc::c_int, libc::sigaction)> = Vec::new();
            for s in catchable() {
                let mut old: libc::sigaction = std::mem::zeroed();
                if libc::sigaction(s, std::ptr::null(), &mut old) == 0 {
                    before.push((s, old));
                }
            }
            // iceoryx2 registers its handlers when its signal handler is first used: now,
            // so that it never does so later over ours.
            let _ = SignalHandler::last_signal();
            for (s, old) in &before {
                match STOP_SIGNALS.iter().position(|x| x == s) {
                    None => {
                        libc::sigaction(*s, old, std::ptr::null_mut());
                    }
                    Some(i) => {
                        let handler = old.sa_sigaction;
                        if handler != libc::SIG_DFL && handler != libc::SIG_IGN {
                            PREVIOUS[i].store(handler, Ordering::SeqCst);
                            let siginfo = (old.sa_flags & libc::SA_SIGINFO != 0) as usize;
                            PREVIOUS_SIGINFO[i].store(siginfo, Ordering::SeqCst);
                        }
                        let mut action: libc::sigaction = std::mem::zeroed();
                        action.sa_sigaction = on_stop_signal
                            as extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void)
                            as usize;
                        // No SA_RESTART: a blocking wait returns at once and sees the flag.
                        action.sa_flags = libc::SA_SIGINFO;
                        libc::sigemptyset(&mut action.sa_mask);
                        libc::sigaction(*s, &action, std::ptr::null_mut());
                    }
                }
            }
        }
    });
}

/// The first SIGINT or SIGTERM this process received since [`install`] (or [`reset`]).
pub fn received() -> Option<libc::c_int> {
    match RECEIVED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// Forgets a received stop signal: for a library host (the Python package) that runs one
/// command after another in one process.
pub fn reset() {
    RECEIVED.store(0, Ordering::SeqCst);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The handlers recorded here are what `install` leaves for one signal.
    fn handler_of(signal: libc::c_int) -> usize {
        // SAFETY: a read-back sigaction into a zeroed struct.
        unsafe {
            let mut now: libc::sigaction = std::mem::zeroed();
            libc::sigaction(signal, std::ptr::null(), &mut now);
            now.sa_sigaction
        }
    }

    /// A SIGTERM stays recorded whatever follows (SIGCONT, a read of iceoryx2's slot,
    /// another SIGINT), and the signals iceoryx2 would keep caught are the process's again.
    /// The test raises real signals in this test process: nothing else here installs or
    /// watches them.
    #[test]
    fn a_stop_signal_survives_sigcont_and_other_signals_stay_the_processes() {
        let cont_before = handler_of(libc::SIGCONT);
        let tstp_before = handler_of(libc::SIGTSTP);
        install();
        install();
        assert_eq!(
            handler_of(libc::SIGCONT),
            cont_before,
            "SIGCONT left as it was"
        );
        assert_eq!(
            handler_of(libc::SIGTSTP),
            tstp_before,
            "SIGTSTP left as it was"
        );
        assert_eq!(received(), None);
        // SAFETY: raising signals whose handlers are ours or the defaults that do nothing
        // harmful (SIGCONT continues a running process).
        unsafe {
            libc::raise(libc::SIGTERM);
            libc::raise(libc::SIGCONT);
            libc::raise(libc::SIGCONT);
        }
        // iceoryx2's reader clears its own slot; ours is untouched by it.
        let _ = SignalHandler::termination_requested();
        assert_eq!(received(), Some(libc::SIGTERM));
        unsafe {
            libc::raise(libc::SIGINT);
        }
        assert_eq!(received(), Some(libc::SIGTERM), "the first signal wins");
        reset();
        assert_eq!(received(), None);
        unsafe {
            libc::raise(libc::SIGINT);
        }
        assert_eq!(received(), Some(libc::SIGINT));
        reset();
    }
}
