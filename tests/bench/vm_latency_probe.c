// The machine's floor for realtime delivery (can_emulator/BUS.md): timer wake-up lateness and
// process-to-process wake-up latency over a SOCK_SEQPACKET socketpair (what the bus uses), with
// the receiver blocked, spinning, or spinning with sched_yield; optionally with every CPU kept
// from halting by SCHED_IDLE spinners (what `m03 can-bus --keep-awake` does).
//   gcc -O2 -o /tmp/vm_latency_probe tests/bench/vm_latency_probe.c
//   /tmp/vm_latency_probe timer CPU PRIO N PERIOD_US [awake]
//   /tmp/vm_latency_probe wake SENDER_CPU RECV_CPU PRIO N PERIOD_US block|spin|yield [awake]
// PRIO > 0: SCHED_FIFO at PRIO; PRIO < 0: nice PRIO; 0: default. Prints p50/p90/p99/p99.9/max.
#define _GNU_SOURCE
#include <errno.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/resource.h>
#include <signal.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}
static void place(int cpu, int prio) {
    if (cpu >= 0) {
        cpu_set_t s; CPU_ZERO(&s); CPU_SET(cpu, &s);
        if (sched_setaffinity(0, sizeof s, &s)) perror("affinity");
    }
    if (prio < 0) {
        if (setpriority(PRIO_PROCESS, 0, prio)) perror("nice");
    }
    if (prio > 0) {
        struct sched_param p = {.sched_priority = prio};
        if (sched_setscheduler(0, SCHED_FIFO, &p)) perror("fifo");
    }
}
static int cmp(const void *a, const void *b) {
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return x < y ? -1 : x > y;
}
static void report(const char *what, int64_t *v, int n) {
    qsort(v, n, sizeof *v, cmp);
    printf("%-40s n=%d p50 %6.1f p90 %6.1f p99 %7.1f p99.9 %7.1f max %8.1f us\n", what, n,
           v[n / 2] / 1e3, v[n * 9 / 10] / 1e3, v[n * 99 / 100] / 1e3, v[n * 999 / 1000] / 1e3,
           v[n - 1] / 1e3);
}
static void sleep_until(int64_t t) {
    struct timespec ts = {.tv_sec = t / 1000000000LL, .tv_nsec = t % 1000000000LL};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
}

static void keep_awake(void) {  // one SCHED_IDLE spinner per CPU; killed with the probe group
    long n = sysconf(_SC_NPROCESSORS_ONLN);
    for (int c = 0; c < n; c++)
        if (fork() == 0) {
            struct sched_param p = {0};
            place(c, 0);
            sched_setscheduler(0, SCHED_IDLE, &p);
            for (;;) __asm__ volatile("pause");
        }
    usleep(100000);
}

int main(int argc, char **argv) {
    if (argc < 2) return 2;
    if (!strcmp(argv[argc - 1], "awake")) { setpgid(0, 0); keep_awake(); }
    if (!strcmp(argv[1], "timer")) {
        int cpu = atoi(argv[2]), prio = atoi(argv[3]), n = atoi(argv[4]);
        int64_t period = atoll(argv[5]) * 1000;
        place(cpu, prio);
        int64_t *v = malloc(n * sizeof *v), t = now_ns() + period;
        for (int i = 0; i < n; i++, t += period) { sleep_until(t); v[i] = now_ns() - t; }
        char label[64]; snprintf(label, sizeof label, "timer cpu%d prio%d", cpu, prio);
        report(label, v, n);
        if (!strcmp(argv[argc - 1], "awake")) { signal(SIGTERM, SIG_IGN); kill(0, SIGTERM); }
        return 0;
    }
    if (!strcmp(argv[1], "wake")) {
        int scpu = atoi(argv[2]), rcpu = atoi(argv[3]), prio = atoi(argv[4]), n = atoi(argv[5]);
        int64_t period = atoll(argv[6]) * 1000;
        const char *mode = argv[7];
        int sv[2];
        if (socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv)) { perror("socketpair"); return 1; }
        pid_t pid = fork();
        if (pid == 0) {  // receiver
            place(rcpu, prio);
            int64_t *v = malloc(n * sizeof *v), stamp;
            for (int i = 0; i < n; i++) {
                ssize_t r;
                if (!strcmp(mode, "block")) r = recv(sv[1], &stamp, sizeof stamp, 0);
                else for (;;) {
                    r = recv(sv[1], &stamp, sizeof stamp, MSG_DONTWAIT);
                    if (r > 0) break;
                    if (!strcmp(mode, "yield")) sched_yield();
                }
                v[i] = now_ns() - stamp;
                send(sv[1], &stamp, sizeof stamp, 0);  // ack so the sender paces
            }
            char label[96];
            snprintf(label, sizeof label, "wake %s cpu%d->cpu%d prio%d", mode, scpu, rcpu, prio);
            report(label, v, n);
            return 0;
        }
        place(scpu, prio);
        int64_t t = now_ns() + period, ack;
        for (int i = 0; i < n; i++, t += period) {
            sleep_until(t);
            int64_t s = now_ns();
            send(sv[0], &s, sizeof s, 0);
            recv(sv[0], &ack, sizeof ack, 0);
        }
        waitpid(pid, NULL, 0);
        if (!strcmp(argv[argc - 1], "awake")) { signal(SIGTERM, SIG_IGN); kill(0, SIGTERM); }
        return 0;
    }
    return 2;
}
