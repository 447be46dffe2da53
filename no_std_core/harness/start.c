/* A freestanding harness for the no_std staticlib: no libc, no start files; a static AArch64 Linux executable that
 * makes its own system calls (write, exit), so the Rust side runs exactly as on a bare-metal target with nothing
 * but a stack and an arena. Built and run by tools/cross/nostd-harness.sh under qemu-aarch64. */
typedef unsigned long size_t;

int tg_nostd_selftest(unsigned char *arena, size_t arena_len, unsigned char *msg, size_t msg_cap);

/* Static working memory for the whole forward pass (the bss costs nothing in the file). */
static unsigned char arena[64u << 20] __attribute__((aligned(64)));
static unsigned char msg[1024];

static long sys3(long nr, long a, long b, long c) {
  register long x8 __asm__("x8") = nr;
  register long x0 __asm__("x0") = a;
  register long x1 __asm__("x1") = b;
  register long x2 __asm__("x2") = c;
  __asm__ volatile("svc #0" : "+r"(x0) : "r"(x8), "r"(x1), "r"(x2) : "memory");
  return x0;
}

static void write_all(const unsigned char *s, size_t n) { sys3(64 /* write */, 1, (long)s, (long)n); }

static __attribute__((noreturn)) void exit_with(int code) {
  for (;;) sys3(93 /* exit */, code, 0, 0);
}

/* Called by the Rust panic handler. */
__attribute__((noreturn)) void harness_abort(void) {
  static const unsigned char m[] = "panic in the no_std forward pass\n";
  write_all(m, sizeof m - 1);
  exit_with(101);
}

__attribute__((noreturn)) void start_c(void) {
  int rc = tg_nostd_selftest(arena, sizeof arena, msg, sizeof msg);
  size_t n = 0;
  while (n < sizeof msg && msg[n]) n++;
  write_all(msg, n);
  write_all((const unsigned char *)"\n", 1);
  exit_with(rc);
}

__asm__(".global _start\n"
        "_start:\n"
        "  mov x29, #0\n"
        "  mov x30, #0\n"
        "  mov x9, sp\n"
        "  and x9, x9, #-16\n"
        "  mov sp, x9\n"
        "  bl start_c\n");
