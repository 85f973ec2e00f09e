//! The first bus of a process raises its open-file limit (a test binary of its own: it changes a
//! process-wide limit, once).

#[test]
fn init_raises_the_open_file_limit_to_the_hard_limit() {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit / setrlimit read or write only the struct given.
    assert_eq!(unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) }, 0);
    if r.rlim_max <= 256 {
        println!(
            "SKIP init_raises_the_open_file_limit: the hard limit is {}",
            r.rlim_max
        );
        return;
    }
    let low = libc::rlimit {
        rlim_cur: 256,
        rlim_max: r.rlim_max,
    };
    // SAFETY: as above.
    assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &low) }, 0);
    teebus::init().expect("GStreamer initialises");
    // SAFETY: as above.
    assert_eq!(unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) }, 0);
    let l = teebus::raise_open_files().expect("the limits are readable");
    assert_eq!(l.before, 256, "{l:?}");
    assert!(
        l.after > 256 && l.after == r.rlim_cur,
        "{l:?}, now {}",
        r.rlim_cur
    );
    assert_eq!(l.after, l.hard, "{l:?}");
    // Many buses' worth of descriptors open past the old soft limit.
    let files: Vec<_> = (0..400)
        .map(|_| std::fs::File::open("/dev/null").expect("a descriptor past 256"))
        .collect();
    assert_eq!(files.len(), 400);
}
