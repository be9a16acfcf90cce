//! The kernels' second thread: one process-wide thread that runs the
//! second half of a split pass while the caller runs the first
//! ([`Helper::at_once`]), and spins for [`SPIN`] after each half before it
//! sleeps, so that the nodes of a plan hand it their halves without
//! waking it. Where a thread is woken through the kernel (tract's rayon
//! pool), a handoff costs tens of microseconds in this VM, as much as the
//! half of a 12 x 12 convolution; a spinning thread sees its half within
//! a microsecond, and yields its core to any other thread that wants it
//! while it waits.
//!
//! One caller at a time: a second caller meanwhile (another pipeline's
//! thread, a test beside another, a half that splits again) runs both of
//! its halves itself, one after the other, as does every caller where the
//! thread could not be started. The halves borrow the caller's stack, so
//! the caller returns, or unwinds, only after the helper's half has
//! ended; a panic in either half resumes in the caller (where panics
//! abort, as in the boards' builds, it ends the process where it
//! happens).

use std::cell::UnsafeCell;
use std::hint;
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::thread::{self, Thread};
use std::time::{Duration, Instant};

/// How long the helper spins for its next half before it sleeps: longer
/// than the gaps between a plan's split nodes (the nodes tract runs
/// between them), short against a camera's frame interval.
const SPIN: Duration = Duration::from_millis(2);

/// Spins between two yields of the core, the helper's and the waiting
/// caller's.
const SPINS_PER_YIELD: u32 = 64;

/// One step of a wait, the `spins`-th: a spin hint, or every
/// [`SPINS_PER_YIELD`]-th step the core yielded; whether it yielded.
fn pause(spins: &mut u32) -> bool {
    *spins = spins.wrapping_add(1);
    let yields = spins.is_multiple_of(SPINS_PER_YIELD);
    if yields {
        thread::yield_now();
    } else {
        hint::spin_loop();
    }
    yields
}

/// The second half's closure and what it gives, on the caller's stack.
struct Task<F, R> {
    half: Option<F>,
    gave: Option<thread::Result<R>>,
}

/// A posted [`Task`], its types erased.
#[derive(Clone, Copy)]
struct Job {
    task: *mut (),
    run: unsafe fn(*mut ()),
}

/// Runs the [`Task`] at `task`, catching its panic.
///
/// # Safety
/// `task` points to a live `Task<F, R>` that nothing else reads or
/// writes until the helper's `ended` count says this half has ended.
unsafe fn run_task<F: FnOnce() -> R, R>(task: *mut ()) {
    // SAFETY: the caller's contract.
    let task = unsafe { &mut *task.cast::<Task<F, R>>() };
    if let Some(half) = task.half.take() {
        task.gave = Some(panic::catch_unwind(AssertUnwindSafe(half)));
    }
}

/// A thread that runs posted halves, and the handoff to it.
pub(super) struct Helper {
    /// Held by the caller whose half the helper runs.
    taken: AtomicBool,
    /// Halves posted so far, and halves ended.
    posted: AtomicUsize,
    ended: AtomicUsize,
    /// Set while the helper sleeps, or is about to.
    asleep: AtomicBool,
    /// The last half posted.
    job: UnsafeCell<Option<Job>>,
    /// The helper's thread, to wake it.
    thread: OnceLock<Thread>,
}

// SAFETY: `job` is written only by the caller holding `taken`, before it
// posts (`posted`, sequentially consistent), and read only by the helper
// after it has seen that post (an acquire load of `posted`); the task it
// points to is read back by the caller only after the helper's release of
// `ended`.
unsafe impl Sync for Helper {}

impl Helper {
    /// The process's helper, its thread started on first use; `None`
    /// where the thread could not be started.
    pub(super) fn get() -> Option<&'static Helper> {
        static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
        *HELPER.get_or_init(Helper::start)
    }

    /// A new helper and its thread, for the life of the process; `None`
    /// where the thread could not be started.
    fn start() -> Option<&'static Helper> {
        let helper: &'static Helper = Box::leak(Box::new(Helper {
            taken: AtomicBool::new(false),
            posted: AtomicUsize::new(0),
            ended: AtomicUsize::new(0),
            asleep: AtomicBool::new(false),
            job: UnsafeCell::new(None),
            thread: OnceLock::new(),
        }));
        let handle = thread::Builder::new()
            .name("istnet-kernels".into())
            .spawn(move || helper.serve())
            .ok()?;
        helper.thread.set(handle.thread().clone()).ok()?;
        Some(helper)
    }

    /// `here` on this thread and `there` on the helper's, at once; both
    /// here, `here` first, where another caller holds the helper.
    pub(super) fn at_once<A, B, F>(&self, here: impl FnOnce() -> A, there: F) -> (A, B)
    where
        F: FnOnce() -> B + Send,
        B: Send,
    {
        if self
            .taken
            .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
            .is_err()
        {
            return (here(), there());
        }
        let mut task = Task {
            half: Some(there),
            gave: None,
        };
        let job = Job {
            task: (&raw mut task).cast(),
            run: run_task::<F, B>,
        };
        // SAFETY: this caller holds `taken`, and the helper reads `job`
        // only after the post below.
        unsafe { *self.job.get() = Some(job) };
        let number = self.posted.fetch_add(1, Ordering::SeqCst) + 1;
        // With the helper's store of `asleep` before its last look at
        // `posted`, one of the two sees the other: it is not left asleep
        // with a half posted.
        if self.asleep.load(Ordering::SeqCst) {
            if let Some(thread) = self.thread.get() {
                thread.unpark();
            }
        }
        let first = panic::catch_unwind(AssertUnwindSafe(here));
        let mut spins = 0u32;
        while self.ended.load(Ordering::Acquire) != number {
            pause(&mut spins);
        }
        self.taken.store(false, Ordering::Release);
        let second = task.gave.take();
        match (first, second) {
            (Ok(a), Some(Ok(b))) => (a, b),
            (Err(payload), _) | (Ok(_), Some(Err(payload))) => panic::resume_unwind(payload),
            (Ok(_), None) => panic!("the kernels' helper ended a half it did not run"),
        }
    }

    /// The helper's thread: each posted half run, spinning for the next
    /// for [`SPIN`], then asleep until one is posted.
    fn serve(&self) {
        let mut served = 0;
        loop {
            let mut since = Instant::now();
            let mut spins = 0u32;
            while self.posted.load(Ordering::Acquire) == served {
                if pause(&mut spins) && since.elapsed() > SPIN {
                    self.asleep.store(true, Ordering::SeqCst);
                    while self.posted.load(Ordering::SeqCst) == served {
                        thread::park();
                    }
                    self.asleep.store(false, Ordering::SeqCst);
                    since = Instant::now();
                }
            }
            served += 1;
            // SAFETY: the post was seen (acquire), so `job` is the
            // poster's, and its task lives until `ended` says this half
            // has ended.
            if let Some(job) = unsafe { *self.job.get() } {
                unsafe { (job.run)(job.task) };
            }
            self.ended.store(served, Ordering::Release);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::sync::atomic::AtomicU64;
    use std::thread::ThreadId;

    fn helper() -> &'static Helper {
        Helper::start().expect("the helper's thread starts")
    }

    #[test]
    fn runs_the_second_half_on_its_thread() {
        let helper = helper();
        let caller = thread::current().id();
        let (here, there): (ThreadId, ThreadId) =
            helper.at_once(|| thread::current().id(), || thread::current().id());
        assert_eq!(here, caller);
        assert_ne!(there, caller);
        assert_eq!(
            helper.thread.get().map(Thread::id),
            Some(there),
            "the second half ran on the helper's own thread"
        );
    }

    #[test]
    fn halves_write_their_own_shares() {
        let helper = helper();
        let mut values = vec![0u64; 1000];
        for round in 1..=200u64 {
            let (a, b) = values.split_at_mut(333);
            helper.at_once(
                || a.iter_mut().for_each(|v| *v += round),
                || b.iter_mut().for_each(|v| *v += 2 * round),
            );
        }
        let sum: u64 = (1..=200).sum();
        assert!(values[..333].iter().all(|&v| v == sum));
        assert!(values[333..].iter().all(|&v| v == 2 * sum));
    }

    #[test]
    fn hands_over_after_the_helper_sleeps() {
        let helper = helper();
        // Posts just before, about at and well after the helper stops
        // spinning and parks: each half is run, none is lost.
        for pause in [SPIN / 2, SPIN, SPIN + SPIN / 4, SPIN * 3, SPIN * 10] {
            thread::sleep(pause);
            let ((), seen) = helper.at_once(|| (), || 7);
            assert_eq!(seen, 7, "after a pause of {pause:?}");
        }
    }

    #[test]
    fn a_caller_meanwhile_runs_both_halves_itself() {
        let helper = helper();
        let caller = thread::current().id();
        let ((inner_here, inner_there), outer_there) = helper.at_once(
            || helper.at_once(|| thread::current().id(), || thread::current().id()),
            || thread::current().id(),
        );
        assert_eq!((inner_here, inner_there), (caller, caller));
        assert_ne!(outer_there, caller);
    }

    #[test]
    fn a_panic_in_either_half_resumes_in_the_caller_after_both_end() {
        let helper = helper();
        let there_ended = AtomicBool::new(false);
        let unwound = panic::catch_unwind(AssertUnwindSafe(|| {
            helper.at_once(
                || panic!("the first half"),
                || {
                    thread::sleep(Duration::from_millis(200));
                    there_ended.store(true, Ordering::SeqCst);
                },
            )
        }));
        let payload = unwound.expect_err("the first half's panic reaches the caller");
        assert_eq!(payload.downcast_ref::<&str>(), Some(&"the first half"));
        assert!(
            there_ended.load(Ordering::SeqCst),
            "the caller unwound only after the second half ended"
        );
        let unwound = panic::catch_unwind(AssertUnwindSafe(|| {
            helper.at_once(|| 0u8, || -> u8 { panic!("the second half") })
        }));
        let payload = unwound.expect_err("the second half's panic reaches the caller");
        assert_eq!(payload.downcast_ref::<&str>(), Some(&"the second half"));
        let (a, b) = helper.at_once(|| 1, || 2);
        assert_eq!((a, b), (1, 2), "the helper serves on after a panic");
    }

    #[test]
    fn callers_on_several_threads_share_it() {
        let helper = helper();
        let total = AtomicU64::new(0);
        thread::scope(|scope| {
            for caller in 0..4u64 {
                let total = &total;
                scope.spawn(move || {
                    for round in 0..500u64 {
                        let (a, b) = helper.at_once(|| caller + round, || caller * round);
                        total.fetch_add(a + b, Ordering::Relaxed);
                    }
                });
            }
        });
        let expected: u64 = (0..4u64)
            .flat_map(|caller| (0..500u64).map(move |round| caller + round + caller * round))
            .sum();
        assert_eq!(total.load(Ordering::Relaxed), expected);
    }
}
