// Preloaded into the GPU test runs by .gpu/run.sh (LD_PRELOAD; tools/gpu/stage.sh builds it into
// .gpu/libnative_stack.so): when a native library aborts or faults (SIGABRT, SIGSEGV, SIGBUS),
// prints the faulting thread's native stack to stderr (glibc's backtrace: exported symbols, else
// library + offset), then lets the signal take the process as it would have. Python's
// faulthandler (PYTHONFAULTHANDLER=1, set beside it) prints the Python stacks first and chains
// to this handler. A diagnostic: it changes nothing while nothing crashes.
#define _GNU_SOURCE
#include <execinfo.h>
#include <signal.h>
#include <stdio.h>
#include <string.h>
#include <sys/syscall.h>
#include <unistd.h>

static void on_signal(int sig) {
  void *frames[128];
  char head[96];
  int n = snprintf(head, sizeof head, "\n==== native stack (signal %d, thread %ld) ====\n", sig,
                   (long)syscall(SYS_gettid));
  if (write(2, head, (size_t)n) < 0) {
  }
  backtrace_symbols_fd(frames, backtrace(frames, 128), 2);
  if (write(2, "==== end of native stack ====\n", 30) < 0) {
  }
  signal(sig, SIG_DFL);
  raise(sig);
}

__attribute__((constructor)) static void install(void) {
  struct sigaction sa;
  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_signal;
  sigaction(SIGABRT, &sa, 0);
  sigaction(SIGSEGV, &sa, 0);
  sigaction(SIGBUS, &sa, 0);
}
