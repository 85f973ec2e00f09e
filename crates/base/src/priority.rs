//! Thread priorities on a loaded machine: the camera's own threads (source, tee, policy and
//! observability legs) must win the CPU over the threads that serve consumers (tee branches,
//! ONNX Runtime's intra-op pool, the loops that read a branch). Those *background* threads run
//! [`background_nice`] steps nicer than the thread that made them (Linux niceness, per thread;
//! lowering a priority needs no privilege, and openral never raises one).
//!
//! ```
//! use openral_base::priority;
//! let before = priority::background_nice();
//! priority::set_background_nice(0).unwrap(); // off: every thread at the process's priority
//! assert_eq!(priority::lower_current_thread(), None);
//! priority::set_background_nice(before).unwrap();
//! ```

use std::sync::atomic::{AtomicI32, Ordering};

/// How many niceness steps a background thread runs below the camera's threads, unless
/// [`BACKGROUND_NICE_ENV`] or [`set_background_nice`] says otherwise (10: about a tenth of the
/// CPU share of a normal thread when both want a core).
pub const BACKGROUND_NICE: i32 = 10;

/// The environment variable read once, at first use, for the setting (`0` turns it off).
pub const BACKGROUND_NICE_ENV: &str = "OPENRAL_BACKGROUND_NICE";

/// The largest setting (Linux niceness spans -20..=19).
pub const MAX_BACKGROUND_NICE: i32 = 39;

const UNSET: i32 = i32::MIN;
static SETTING: AtomicI32 = AtomicI32::new(UNSET);

/// The setting now: [`BACKGROUND_NICE`], the environment's, or the last [`set_background_nice`].
pub fn background_nice() -> i32 {
    let now = SETTING.load(Ordering::Acquire);
    if now != UNSET {
        return now;
    }
    // An invalid value is refused where a pipeline or a session is made (check_env); a thread
    // that reads the setting before any of them keeps the default.
    let from_env =
        nice_from(std::env::var(BACKGROUND_NICE_ENV).ok().as_deref()).unwrap_or(BACKGROUND_NICE);
    let _ = SETTING.compare_exchange(UNSET, from_env, Ordering::AcqRel, Ordering::Acquire);
    SETTING.load(Ordering::Acquire)
}

/// Checks [`BACKGROUND_NICE_ENV`] (unset is fine), so that a pipeline or a detector made with
/// an invalid value says so instead of running with the default.
///
/// # Errors
/// The variable is set to something other than a whole number in `0..=`[`MAX_BACKGROUND_NICE`].
pub fn check_env() -> Result<(), crate::FormatError> {
    nice_from(std::env::var(BACKGROUND_NICE_ENV).ok().as_deref()).map(|_| ())
}

fn nice_from(value: Option<&str>) -> Result<i32, crate::FormatError> {
    let Some(v) = value else {
        return Ok(BACKGROUND_NICE);
    };
    v.trim()
        .parse::<i32>()
        .ok()
        .filter(|n| (0..=MAX_BACKGROUND_NICE).contains(n))
        .ok_or_else(|| {
            crate::FormatError(format!(
                "{BACKGROUND_NICE_ENV}={v:?} is invalid: a whole number of niceness steps in \
                 0..={MAX_BACKGROUND_NICE} (0 turns background priorities off); unset it for \
                 the default {BACKGROUND_NICE}"
            ))
        })
}

/// Sets how much nicer background threads made from now on run (0: not at all); threads
/// already made keep theirs.
///
/// # Errors
/// The setting is outside `0..=`[`MAX_BACKGROUND_NICE`]; nothing changes then.
pub fn set_background_nice(steps: i32) -> Result<(), crate::FormatError> {
    if !(0..=MAX_BACKGROUND_NICE).contains(&steps) {
        return Err(crate::FormatError(format!(
            "background niceness {steps} is invalid (0..={MAX_BACKGROUND_NICE}; 0 turns it off)"
        )));
    }
    SETTING.store(steps, Ordering::Release);
    Ok(())
}

/// Makes the calling thread a background thread: [`background_nice`] steps nicer than it is
/// (at most 19). Returns the niceness it has now, or `None` where nothing changed (the setting
/// is 0, the platform has no per-thread niceness, or the system refused).
pub fn lower_current_thread() -> Option<i32> {
    let steps = background_nice();
    if steps == 0 {
        return None;
    }
    lower_by(steps)
}

#[cfg(target_os = "linux")]
fn lower_by(steps: i32) -> Option<i32> {
    // SAFETY: gettid, getpriority and setpriority only read and set the calling thread's
    // scheduling attributes; on Linux a PRIO_PROCESS id that is a thread id names that thread.
    unsafe {
        let tid = libc::gettid() as libc::id_t;
        *libc::__errno_location() = 0;
        let now = libc::getpriority(libc::PRIO_PROCESS, tid);
        if now == -1 && *libc::__errno_location() != 0 {
            return None;
        }
        let target = (now + steps).min(19);
        if target <= now {
            return None;
        }
        (libc::setpriority(libc::PRIO_PROCESS, tid, target) == 0).then_some(target)
    }
}

#[cfg(not(target_os = "linux"))]
fn lower_by(_steps: i32) -> Option<i32> {
    None
}

/// The calling thread's niceness (Linux), for checks.
pub fn current_nice() -> Option<i32> {
    #[cfg(target_os = "linux")]
    // SAFETY: as in `lower_by`.
    unsafe {
        let tid = libc::gettid() as libc::id_t;
        *libc::__errno_location() = 0;
        let now = libc::getpriority(libc::PRIO_PROCESS, tid);
        (now != -1 || *libc::__errno_location() == 0).then_some(now)
    }
    #[cfg(not(target_os = "linux"))]
    None
}

/// Spawns a named background thread: it lowers itself ([`lower_current_thread`]) and runs `f`.
pub fn spawn_background<F>(name: &str, f: F) -> std::io::Result<std::thread::JoinHandle<()>>
where
    F: FnOnce() + Send + 'static,
{
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            lower_current_thread();
            f();
        })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_background_thread_runs_nicer_than_its_maker() {
        set_background_nice(5).unwrap();
        let maker = current_nice().unwrap();
        let got = spawn_background("t", move || {
            let now = current_nice().unwrap();
            assert_eq!(now, (maker + 5).min(19));
        })
        .unwrap()
        .join();
        assert!(got.is_ok());
        assert_eq!(current_nice(), Some(maker), "the maker keeps its priority");
        assert!(set_background_nice(40).is_err());
        assert!(set_background_nice(-1).is_err());
        assert_eq!(background_nice(), 5);
    }

    #[test]
    fn an_invalid_setting_in_the_environment_is_refused_with_its_name() {
        assert_eq!(nice_from(None).unwrap(), BACKGROUND_NICE);
        assert_eq!(nice_from(Some(" 0 ")).unwrap(), 0);
        assert_eq!(nice_from(Some("39")).unwrap(), 39);
        for bad in ["", "ten", "-1", "40", "1.5"] {
            let e = nice_from(Some(bad)).unwrap_err().0;
            assert!(
                e.contains(BACKGROUND_NICE_ENV) && e.contains("0..=39"),
                "{bad}: {e}"
            );
        }
    }
}
