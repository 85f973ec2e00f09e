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

use std::sync::atomic::{AtomicI32, AtomicU64, Ordering};

/// How many niceness steps a background thread runs below the camera's threads, unless
/// [`BACKGROUND_NICE_ENV`] or [`set_background_nice`] says otherwise (10: about a tenth of the
/// CPU share of a normal thread when both want a core).
pub const BACKGROUND_NICE: i32 = 10;

/// The environment variable read once, at first use, for the setting (`0` turns it off).
pub const BACKGROUND_NICE_ENV: &str = "OPENRAL_BACKGROUND_NICE";

/// The largest setting (Linux niceness spans -20..=19).
pub const MAX_BACKGROUND_NICE: i32 = 39;

/// The environment variable read once, at first use, for [`background_idle`] (`1` on, `0` off).
pub const BACKGROUND_IDLE_ENV: &str = "OPENRAL_BACKGROUND_IDLE";

const UNSET: i32 = i32::MIN;
static SETTING: AtomicI32 = AtomicI32::new(UNSET);
static IDLE: AtomicI32 = AtomicI32::new(UNSET);
static GENERATION: AtomicU64 = AtomicU64::new(0);

/// Counts the changes of the settings ([`set_background_nice`], [`set_background_idle`]; setting
/// the value a setting has is no change): a
/// thread kept for reuse that was made under another count ends instead of serving again, so
/// the next work gets a thread with the settings of now.
pub fn generation() -> u64 {
    GENERATION.load(Ordering::Acquire)
}

/// Whether background threads also take Linux's `SCHED_IDLE` policy, unless
/// [`BACKGROUND_IDLE_ENV`] or [`set_background_idle`] says otherwise.
pub const BACKGROUND_IDLE: bool = false;

/// Whether the background work that runs only native code (tee branches' workers and ONNX
/// Runtime's pool, [`spawn_background`]; the CPU tier's inference, [`run_background`]) also
/// takes Linux's `SCHED_IDLE` policy, while
/// [`background_nice`] is above 0: a camera thread that wakes then takes the core from them at
/// once, where niceness only shrinks their share. Threads that take Python's GIL (the loops that
/// read a branch, [`lower_current_thread`]) stay on niceness alone: a starved `SCHED_IDLE`
/// thread holding the GIL would hold up every Python thread, the doors' included.
pub fn background_idle() -> bool {
    let now = IDLE.load(Ordering::Acquire);
    if now != UNSET {
        return now == 1;
    }
    // An invalid value is refused where a pipeline or a session is made (check_env).
    let from_env =
        idle_from(std::env::var(BACKGROUND_IDLE_ENV).ok().as_deref()).unwrap_or(BACKGROUND_IDLE);
    let _ = IDLE.compare_exchange(
        UNSET,
        i32::from(from_env),
        Ordering::AcqRel,
        Ordering::Acquire,
    );
    IDLE.load(Ordering::Acquire) == 1
}

/// Sets [`background_idle`] for background threads made from now on.
pub fn set_background_idle(on: bool) {
    let before = background_idle();
    IDLE.store(i32::from(on), Ordering::Release);
    if before != on {
        GENERATION.fetch_add(1, Ordering::AcqRel);
    }
}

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
    nice_from(std::env::var(BACKGROUND_NICE_ENV).ok().as_deref())?;
    idle_from(std::env::var(BACKGROUND_IDLE_ENV).ok().as_deref()).map(|_| ())
}

fn idle_from(value: Option<&str>) -> Result<bool, crate::FormatError> {
    match value.map(str::trim) {
        None => Ok(BACKGROUND_IDLE),
        Some("1") => Ok(true),
        Some("0") => Ok(false),
        Some(_) => Err(crate::FormatError(format!(
            "{BACKGROUND_IDLE_ENV}={:?} is invalid: 1 (background threads on SCHED_IDLE) or 0 \
             (niceness alone); unset it for the default {}",
            value.unwrap_or_default(),
            u8::from(BACKGROUND_IDLE)
        ))),
    }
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
    let before = background_nice();
    SETTING.store(steps, Ordering::Release);
    if before != steps {
        GENERATION.fetch_add(1, Ordering::AcqRel);
    }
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

/// Spawns a named background thread for native work (it never takes Python's GIL): it lowers
/// itself ([`lower_current_thread`]), takes `SCHED_IDLE` where [`background_idle`] is on, and
/// runs `f`.
pub fn spawn_background<F>(name: &str, f: F) -> std::io::Result<std::thread::JoinHandle<()>>
where
    F: FnOnce() + Send + 'static,
{
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            lower_current_thread();
            if background_nice() > 0 && background_idle() {
                idle_current_thread();
            }
            f();
        })
}

/// Runs `f`, native work called from a thread that must keep its own policy (a loop that takes
/// Python's GIL between calls), where background work runs: on a thread made for the call,
/// lowered and on `SCHED_IDLE`, while the caller waits; on the calling thread itself where
/// [`background_idle`] is off, [`background_nice`] is 0, the caller already is a `SCHED_IDLE`
/// thread, or no thread can be made. A panic in `f` reaches the caller. Making the thread costs
/// about 0.1 ms (measured on a 2-core VM), for work such as an inference of tens of ms.
pub fn run_background<T: Send, F: FnOnce() -> T + Send>(f: F) -> T {
    if background_nice() == 0 || !background_idle() || current_is_idle() {
        return f();
    }
    let work = std::sync::Mutex::new(Some(f));
    let ran = std::thread::scope(|s| {
        let thread = std::thread::Builder::new()
            .name("openral-infer".into())
            .spawn_scoped(s, || {
                lower_current_thread();
                idle_current_thread();
                crate::sync::lock(&work).take().map(|f| f())
            })
            .ok()?;
        thread
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    });
    match ran {
        Some(out) => out,
        // No thread could be made: the work was not taken and runs here.
        None => (crate::sync::lock(&work).take().expect("the work runs once"))(),
    }
}

#[cfg(target_os = "linux")]
fn current_is_idle() -> bool {
    // SAFETY: sched_getscheduler(0) only reads the calling thread's policy.
    unsafe { libc::sched_getscheduler(0) == libc::SCHED_IDLE }
}

#[cfg(not(target_os = "linux"))]
fn current_is_idle() -> bool {
    false
}

#[cfg(target_os = "linux")]
fn idle_current_thread() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler with pid 0 sets only the calling thread's policy; SCHED_IDLE
    // lowers it, which needs no privilege. A refusal leaves the thread on niceness alone.
    unsafe {
        libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
    }
}

#[cfg(not(target_os = "linux"))]
fn idle_current_thread() {}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The tests that switch the process-wide idle setting, one at a time.
    static IDLE_TESTS: std::sync::Mutex<()> = std::sync::Mutex::new(());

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

    #[cfg(target_os = "linux")]
    #[test]
    fn an_idle_background_thread_takes_sched_idle_and_its_maker_keeps_its_policy() {
        let _one = crate::sync::lock(&IDLE_TESTS);
        // SAFETY: sched_getscheduler(0) only reads the calling thread's policy.
        let policy = || unsafe { libc::sched_getscheduler(0) };
        let maker = policy();
        set_background_idle(true);
        let got = spawn_background("t", move || assert_eq!(policy(), libc::SCHED_IDLE))
            .unwrap()
            .join();
        assert!(got.is_ok(), "the background thread is SCHED_IDLE");
        assert_eq!(policy(), maker);
        // A thread lowered in place (a Python loop's: it takes the GIL) keeps its policy.
        let got = std::thread::spawn(move || {
            set_background_idle(true);
            lower_current_thread();
            assert_eq!(policy(), maker);
        })
        .join();
        set_background_idle(false);
        assert!(got.is_ok(), "lower_current_thread takes niceness only");
        let got = spawn_background("t", move || assert_ne!(policy(), libc::SCHED_IDLE))
            .unwrap()
            .join();
        assert!(
            got.is_ok(),
            "off again: threads made after keep the normal policy"
        );
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn background_work_runs_on_sched_idle_and_comes_back_with_its_result() {
        let _one = crate::sync::lock(&IDLE_TESTS);
        // SAFETY: sched_getscheduler(0) only reads the calling thread's policy.
        let policy = || unsafe { libc::sched_getscheduler(0) };
        let got = std::thread::spawn(move || {
            let me = std::thread::current().id();
            set_background_idle(true);
            let (p, other) = run_background(|| (policy(), std::thread::current().id() != me));
            assert_eq!(
                (p, other),
                (libc::SCHED_IDLE, true),
                "a SCHED_IDLE thread of its own"
            );
            assert_ne!(policy(), libc::SCHED_IDLE, "the caller keeps its policy");
            let mut borrowed = vec![1, 2];
            run_background(|| borrowed.push(3)); // it may borrow the caller's data
            assert_eq!(borrowed, [1, 2, 3]);
            let panicked = std::panic::catch_unwind(|| run_background(|| panic!("in the work")));
            assert!(panicked.is_err(), "a panic reaches the caller");
            set_background_idle(false);
            assert_eq!(
                run_background(|| std::thread::current().id()),
                me,
                "off: inline"
            );
        })
        .join();
        assert!(got.is_ok());
    }

    #[test]
    fn an_invalid_setting_in_the_environment_is_refused_with_its_name() {
        assert_eq!(nice_from(None).unwrap(), BACKGROUND_NICE);
        assert_eq!(nice_from(Some(" 0 ")).unwrap(), 0);
        assert_eq!(nice_from(Some("39")).unwrap(), 39);
        assert_eq!(idle_from(None).unwrap(), BACKGROUND_IDLE);
        assert!(idle_from(Some(" 1 ")).unwrap());
        assert!(!idle_from(Some("0")).unwrap());
        for bad in ["", "yes", "2"] {
            let e = idle_from(Some(bad)).unwrap_err().0;
            assert!(e.contains(BACKGROUND_IDLE_ENV), "{e}");
        }
        for bad in ["", "ten", "-1", "40", "1.5"] {
            let e = nice_from(Some(bad)).unwrap_err().0;
            assert!(
                e.contains(BACKGROUND_NICE_ENV) && e.contains("0..=39"),
                "{bad}: {e}"
            );
        }
    }
}
