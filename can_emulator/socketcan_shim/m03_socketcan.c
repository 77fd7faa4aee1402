/* m03_socketcan.c — LD_PRELOAD library: unmodified SocketCAN programs on the emulated CAN bus.
 *
 * socket(PF_CAN, SOCK_RAW, CAN_RAW) returns one end of an AF_UNIX SOCK_SEQPACKET socketpair (a
 * real descriptor: poll/select/epoll work on it). bind() to a mapped interface name joins that
 * channel's bus server (can_emulator/bus_server.py, wire protocol can_emulator/bus_protocol.py)
 * as a member. A helper thread per socket reads the server's FRAME datagrams, holds each frame
 * until its modelled end-of-frame time on the realtime clock (OS sleep, then a short yielding
 * spin) and then writes it into the socketpair, so the program's read/recv/recvmsg and its
 * poll/select/epoll see it exactly when a kernel socket would. Writes go straight to the server
 * (stamped with the send time) with SocketCAN's ENOBUFS when the transmit queue is full. The
 * server sends the socket every frame, its own echoed: filters, the error mask and
 * CAN_RAW_RECV_OWN_MSGS are applied here as the kernel applies them, and the own echoes tell
 * exactly when a queued frame has left the queue (its end of frame), with no round trip.
 *
 * Interposed: socket bind connect close read write send recv sendto recvfrom sendmsg recvmsg
 * readv writev sendmmsg recvmmsg dup dup2 dup3 fcntl(F_DUPFD) setsockopt getsockopt getsockname ioctl if_nametoindex
 * if_indextoname (and __read_chk __recv_chk __recvfrom_chk). Every other socket, descriptor and
 * call passes through untouched. Configuration (environment):
 *   M03_CAN_MAP        "can0=m03,can1=other": interface name -> bus channel (default "can0=m03")
 *   M03_CAN_MAP_FILE   a file of "ifname = channel" lines (# comments), instead of M03_CAN_MAP
 *   M03_CAN_DIR        bus socket directory (else $XDG_RUNTIME_DIR/m03-can, else /tmp/m03-can-UID)
 *   M03_CAN_TIMESTAMPS "wall" (default: CLOCK_REALTIME, as the kernel) or "bus" (seconds since
 *                      the bus server started: the bus's own modelled timestamps)
 *   M03_CAN_SPIN_US    busy-poll this long before a frame is due (default 200)
 *   M03_CAN_BUSY_POLL_US  keep polling the server this long after each datagram (default 0)
 *   M03_CAN_TX_QUEUE_LEN  this socket's transmit queue, 1..65536 frames (unset: the server's default)
 *   M03_CAN_QUIET=1    no diagnostics on stderr
 * Scheduling and CPU placement are inherited: run the program under `chrt -f 10 taskset -c 1`.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <net/if.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/eventfd.h>
#include <sys/ioctl.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/time.h>
#include <sys/uio.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <linux/sockios.h>

#ifndef SO_TIMESTAMP_OLD
#define SO_TIMESTAMP_OLD SO_TIMESTAMP
#define SO_TIMESTAMPNS_OLD SO_TIMESTAMPNS
#endif
#ifndef SO_TIMESTAMP_NEW
#define SO_TIMESTAMP_NEW 63
#define SO_TIMESTAMPNS_NEW 64
#endif
#ifndef SO_RXQ_OVFL
#define SO_RXQ_OVFL 40
#endif
#ifndef CAN_RAW_XL_FRAMES
#define CAN_RAW_XL_FRAMES 7
#endif
#ifndef SIOCGSTAMP_OLD
#define SIOCGSTAMP_OLD 0x8906
#define SIOCGSTAMPNS_OLD 0x8907
#endif

/* ---- wire protocol (can_emulator/bus_protocol.py) ------------------------------------------ */
enum { HELLO = 1, SEND = 2, WAIT = 3, CTRL = 4, BYE = 5, COMMIT = 6,
       WELCOME = 16, FRAME = 17, WAKE = 18, REPLY = 19, NOTICE = 20 };
#define PROTOCOL_VERSION 1
#define FRAME_OWN 0x01
#define REPLY_MORE 0x01         /* REPLY: more pieces of this answer follow */
#define HDR 16
#define MAX_DGRAM (16 + 8192 * 32)   /* bus_protocol.MAX_DATAGRAM */

struct hdr { uint8_t type, flags; uint16_t res; uint32_t aux; int64_t time_ns; } __attribute__((packed));

/* ---- what the helper thread hands the program through the socketpair ------------------------ */
struct rec { struct can_frame f; int64_t t_ns; uint32_t flags; uint32_t drops; };

#define MAX_IFACES 32
#define IFINDEX_BASE 0x4d3000   /* far above real interface indices */
#define MAX_FD 65536
#define PENDING_MAX 8192
#define MAX_FILTERS 512         /* CAN_RAW_FILTER_MAX */

struct iface { char name[IFNAMSIZ]; char channel[72]; };
static struct iface g_if[MAX_IFACES];
static int g_nif;
static int g_config_bad;
static char g_config_err[256];
static pthread_once_t g_once = PTHREAD_ONCE_INIT;
static int g_ts_bus, g_quiet, g_spin_ns = 200000, g_busy_ns, g_txq;
static int64_t g_wall_minus_mono;

struct pending { int64_t t_ns; uint32_t flags; int own; struct can_frame f; };

struct ssock {
    int fd, pfd, srv, wake;
    int refs;                    /* descriptors of the program that are this socket (dup) */
    pid_t pid;
    pthread_t thr;
    int thr_started;
    pthread_mutex_t mu;
    pthread_cond_t cv;
    int ifindex;                 /* bound interface; 0 = not bound */
    /* options, as the kernel's raw socket keeps them */
    struct can_filter *filters;
    int nfilters;
    can_err_mask_t err_mask;
    int loopback, recv_own, fd_frames, join_filters, ts, tsns, rxq_ovfl;
    /* bus membership */
    int64_t epoch_ns;
    int tx_queue_len;
    int inflight;                /* frames of this socket queued or on the wire */
    int own_pending;             /* own echoes received, not yet at their end of frame */
    int need_sync;               /* the server changed the queue (bus-off): ask it */
    int bus_off;
    volatile int dead;           /* the server went away */
    char dead_why[160];
    char pending_error[256];     /* a NOTICE error: the next send fails with it */
    uint32_t next_req, reply_id;
    char *reply;                 /* JSON body of the REPLY with reply_id */
    char *part;                  /* helper thread: the pieces so far of a REPLY in pieces */
    size_t part_len;
    uint32_t part_id;
    /* helper thread only */
    struct pending *pend;
    int p_head, p_len;
    uint32_t drops;
    uint64_t n_frames, n_own, n_released, n_delivered;
    /* program side */
    int64_t last_ts_ns;
    int have_last_ts;
};

static struct ssock *g_socks[MAX_FD];

/* ---- the real functions -------------------------------------------------------------------- */
static int (*r_socket)(int, int, int);
static int (*r_bind)(int, const struct sockaddr *, socklen_t);
static int (*r_connect)(int, const struct sockaddr *, socklen_t);
static int (*r_close)(int);
static ssize_t (*r_read)(int, void *, size_t);
static ssize_t (*r_write)(int, const void *, size_t);
static ssize_t (*r_send)(int, const void *, size_t, int);
static ssize_t (*r_recv)(int, void *, size_t, int);
static ssize_t (*r_sendto)(int, const void *, size_t, int, const struct sockaddr *, socklen_t);
static ssize_t (*r_recvfrom)(int, void *, size_t, int, struct sockaddr *, socklen_t *);
static ssize_t (*r_sendmsg)(int, const struct msghdr *, int);
static ssize_t (*r_recvmsg)(int, struct msghdr *, int);
static int (*r_setsockopt)(int, int, int, const void *, socklen_t);
static int (*r_getsockopt)(int, int, int, void *, socklen_t *);
static int (*r_ioctl)(int, unsigned long, ...);
static int (*r_getsockname)(int, struct sockaddr *, socklen_t *);
static unsigned (*r_if_nametoindex)(const char *);
static char *(*r_if_indextoname)(unsigned, char *);
static int (*r_dup)(int);
static int (*r_dup2)(int, int);
static int (*r_dup3)(int, int, int);
static int (*r_fcntl)(int, int, ...);
static int (*r_fcntl64)(int, int, ...);
static ssize_t (*r_readv)(int, const struct iovec *, int);
static ssize_t (*r_writev)(int, const struct iovec *, int);
static int (*r_recvmmsg)(int, struct mmsghdr *, unsigned int, int, struct timespec *);
static int (*r_sendmmsg)(int, struct mmsghdr *, unsigned int, int);
static ssize_t (*r_read_chk)(int, void *, size_t, size_t);
static ssize_t (*r_recv_chk)(int, void *, size_t, size_t, int);
static ssize_t (*r_recvfrom_chk)(int, void *, size_t, size_t, int, struct sockaddr *, socklen_t *);

#define REAL(name) do { if (!r_##name) r_##name = dlsym(RTLD_NEXT, #name); } while (0)

static void load_real(void)
{
    REAL(socket); REAL(bind); REAL(connect); REAL(close); REAL(read); REAL(write); REAL(send);
    REAL(recv); REAL(sendto); REAL(recvfrom); REAL(sendmsg); REAL(recvmsg); REAL(setsockopt);
    REAL(getsockopt); REAL(ioctl); REAL(getsockname); REAL(if_nametoindex); REAL(if_indextoname);
    REAL(readv); REAL(writev); REAL(recvmmsg); REAL(sendmmsg); REAL(dup); REAL(dup2); REAL(dup3);
    REAL(fcntl);
    if (!r_fcntl64) r_fcntl64 = dlsym(RTLD_NEXT, "fcntl64");
    if (!r_read_chk) r_read_chk = dlsym(RTLD_NEXT, "__read_chk");
    if (!r_recv_chk) r_recv_chk = dlsym(RTLD_NEXT, "__recv_chk");
    if (!r_recvfrom_chk) r_recvfrom_chk = dlsym(RTLD_NEXT, "__recvfrom_chk");
}

static void warnx_(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void warnx_(const char *fmt, ...)
{
    if (g_quiet)
        return;
    char buf[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    int saved = errno;
    dprintf(2, "m03-socketcan: %s\n", buf);
    errno = saved;
}

static int64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t wall_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* ---- configuration ------------------------------------------------------------------------- */
static int valid_channel(const char *c)
{
    size_t n = strlen(c);
    if (n < 1 || n > 64)
        return 0;
    for (; *c; c++)
        if (!((*c >= 'a' && *c <= 'z') || (*c >= 'A' && *c <= 'Z') || (*c >= '0' && *c <= '9') ||
              *c == '_' || *c == '.' || *c == '-'))
            return 0;
    return 1;
}

static char *trim(char *s)
{
    while (*s == ' ' || *s == '\t')
        s++;
    char *e = s + strlen(s);
    while (e > s && (e[-1] == ' ' || e[-1] == '\t' || e[-1] == '\n' || e[-1] == '\r'))
        *--e = 0;
    return s;
}

static int add_mapping(char *entry, const char *where)
{
    char *eq = strchr(entry, '=');
    if (!eq) {
        snprintf(g_config_err, sizeof g_config_err, "%s: entry '%s' is not ifname=channel", where, entry);
        return -1;
    }
    *eq = 0;
    char *name = trim(entry), *chan = trim(eq + 1);
    int bad = 0;
    for (const char *c = name; *c; c++)
        bad |= *c <= ' ' || *c == '/' || *c == '"' || *c == '\\' || *c == ',' || *c == '#' || *c == 0x7f;
    if (!*name || strlen(name) >= IFNAMSIZ || bad) {
        snprintf(g_config_err, sizeof g_config_err, "%s: bad interface name '%s' (1-%d characters, "
                 "no blanks / \" \\ , #)", where, name, IFNAMSIZ - 1);
        return -1;
    }
    if (!valid_channel(chan)) {
        snprintf(g_config_err, sizeof g_config_err,
                 "%s: bad channel name '%s' for %s (1-64 of A-Z a-z 0-9 _ . -)", where, chan, name);
        return -1;
    }
    for (int i = 0; i < g_nif; i++)
        if (!strcmp(g_if[i].name, name)) {
            snprintf(g_config_err, sizeof g_config_err, "%s: interface %s mapped twice", where, name);
            return -1;
        }
    if (g_nif == MAX_IFACES) {
        snprintf(g_config_err, sizeof g_config_err, "%s: more than %d interfaces", where, MAX_IFACES);
        return -1;
    }
    snprintf(g_if[g_nif].name, IFNAMSIZ, "%s", name);
    snprintf(g_if[g_nif].channel, sizeof g_if[g_nif].channel, "%s", chan);
    g_nif++;
    return 0;
}

static int env_int(const char *name, int def, int lo, int hi)
{
    const char *v = getenv(name);
    if (!v || !*v)
        return def;
    char *end;
    long x = strtol(v, &end, 10);
    if (*end || x < lo || x > hi) {
        snprintf(g_config_err, sizeof g_config_err, "%s=%s: an integer %d..%d", name, v, lo, hi);
        g_config_bad = 1;
        return def;
    }
    return (int)x;
}

static void init_config(void)
{
    load_real();
    g_quiet = getenv("M03_CAN_QUIET") && strcmp(getenv("M03_CAN_QUIET"), "0");
    const char *file = getenv("M03_CAN_MAP_FILE");
    const char *map = getenv("M03_CAN_MAP");
    if (file && *file) {
        FILE *f = fopen(file, "re");
        if (!f) {
            snprintf(g_config_err, sizeof g_config_err, "M03_CAN_MAP_FILE %s: %s", file, strerror(errno));
            g_config_bad = 1;
        } else {
            char line[256];
            int n = 0;
            while (fgets(line, sizeof line, f)) {
                n++;
                char *h = strchr(line, '#');
                if (h)
                    *h = 0;
                char *t = trim(line);
                if (!*t)
                    continue;
                char where[300];
                snprintf(where, sizeof where, "%s line %d", file, n);
                if (add_mapping(t, where) < 0) {
                    g_config_bad = 1;
                    break;
                }
            }
            fclose(f);
        }
    } else {
        char buf[2048];
        snprintf(buf, sizeof buf, "%s", (map && *map) ? map : "can0=m03");
        char *save = NULL;
        for (char *tok = strtok_r(buf, ",", &save); tok; tok = strtok_r(NULL, ",", &save)) {
            char *t = trim(tok);
            if (!*t)
                continue;
            if (add_mapping(t, "M03_CAN_MAP") < 0) {
                g_config_bad = 1;
                break;
            }
        }
    }
    const char *ts = getenv("M03_CAN_TIMESTAMPS");
    if (ts && *ts && strcmp(ts, "wall") && strcmp(ts, "bus")) {
        snprintf(g_config_err, sizeof g_config_err, "M03_CAN_TIMESTAMPS=%s: 'wall' or 'bus'", ts);
        g_config_bad = 1;
    }
    g_ts_bus = ts && !strcmp(ts, "bus");
    g_spin_ns = env_int("M03_CAN_SPIN_US", 200, 0, 100000) * 1000;
    g_busy_ns = env_int("M03_CAN_BUSY_POLL_US", 0, 0, 1000000) * 1000;
    /* 0 = unset (the HELLO says null: the server's default); an explicit 0 is refused, as the
     * server and the python-can interface refuse it (65536: bus_protocol.MAX_TX_QUEUE_LEN) */
    g_txq = env_int("M03_CAN_TX_QUEUE_LEN", 0, 1, 65536);
    g_wall_minus_mono = wall_ns() - mono_ns();
}

static void init(void) { pthread_once(&g_once, init_config); }

static int iface_by_name(const char *name)
{
    for (int i = 0; i < g_nif; i++)
        if (!strncmp(g_if[i].name, name, IFNAMSIZ))
            return i;
    return -1;
}

static int iface_by_index(int idx)
{
    int i = idx - IFINDEX_BASE;
    return (i >= 0 && i < g_nif) ? i : -1;
}

static struct ssock *lookup(int fd)
{
    if (fd < 0 || fd >= MAX_FD)
        return NULL;
    struct ssock *s = __atomic_load_n(&g_socks[fd], __ATOMIC_ACQUIRE);
    if (s && s->pid != getpid())
        return NULL;   /* inherited through fork: the helper thread lives in the parent only */
    return s;
}

/* ---- minimal JSON reading (the server's small, flat answers) ------------------------------- */
/* position just after "key": at nesting depth 1 of the object starting at js, or NULL */
static const char *json_top(const char *js, const char *key)
{
    int depth = 0, in_str = 0;
    size_t klen = strlen(key);
    for (const char *p = js; *p; p++) {
        if (in_str) {
            if (*p == '\\' && p[1])
                p++;
            else if (*p == '"')
                in_str = 0;
            continue;
        }
        if (*p == '{' || *p == '[')
            depth++;
        else if (*p == '}' || *p == ']')
            depth--;
        else if (*p == '"') {
            if (depth == 1 && !strncmp(p + 1, key, klen) && p[1 + klen] == '"') {
                const char *q = p + 2 + klen;
                while (*q == ' ')
                    q++;
                if (*q == ':') {
                    q++;
                    while (*q == ' ')
                        q++;
                    return q;
                }
            }
            in_str = 1;
        }
    }
    return NULL;
}

static int json_int(const char *js, const char *key, long long *out)
{
    const char *v = json_top(js, key);
    if (!v || !(*v == '-' || (*v >= '0' && *v <= '9')))
        return -1;
    *out = strtoll(v, NULL, 10);
    return 0;
}

static int json_str(const char *js, const char *key, char *out, size_t n)
{
    const char *v = json_top(js, key);
    if (!v || *v != '"')
        return -1;
    size_t i = 0;
    for (v++; *v && *v != '"' && i + 1 < n; v++) {
        if (*v == '\\' && v[1])
            v++;
        out[i++] = *v;
    }
    out[i] = 0;
    return 0;
}

/* ---- talking to the server ----------------------------------------------------------------- */
static int socket_dir(char *out, size_t n)
{
    const char *d = getenv("M03_CAN_DIR");
    const char *x = getenv("XDG_RUNTIME_DIR");
    if (d && *d)
        snprintf(out, n, "%s", d);
    else if (x && *x)
        snprintf(out, n, "%s/m03-can", x);
    else
        snprintf(out, n, "/tmp/m03-can-%u", (unsigned)getuid());
    struct stat st;
    if (stat(out, &st) == 0) {
        if (st.st_uid != getuid()) {
            warnx_("bus socket directory %s belongs to uid %u, not to this user: refused", out,
                   (unsigned)st.st_uid);
            return -1;
        }
        if (st.st_mode & 022) {
            warnx_("bus socket directory %s is writable by other users: refused", out);
            return -1;
        }
    }
    return 0;
}

static int srv_send(struct ssock *s, uint8_t type, uint32_t aux, int64_t t, const void *payload, size_t n)
{
    char buf[HDR + 4096];
    if (n > sizeof buf - HDR) {
        errno = EMSGSIZE;
        return -1;
    }
    struct hdr h = { type, 0, 0, aux, t };
    memcpy(buf, &h, HDR);
    if (n)
        memcpy(buf + HDR, payload, n);
    ssize_t r = r_send(s->srv, buf, HDR + n, MSG_NOSIGNAL);
    return r < 0 ? -1 : 0;
}

static int recv_own_effective(struct ssock *s) { return s->loopback && s->recv_own; }

static void mark_dead(struct ssock *s, const char *why)
{
    pthread_mutex_lock(&s->mu);
    if (!s->dead) {
        s->dead = 1;
        snprintf(s->dead_why, sizeof s->dead_why, "%s", why);
    }
    pthread_cond_broadcast(&s->cv);
    pthread_mutex_unlock(&s->mu);
}

/* A control request answered by the server (the helper thread delivers the REPLY). Returns the
 * malloc'ed JSON reply or NULL (errno set). */
static char *request(struct ssock *s, const char *json_req)
{
    pthread_mutex_lock(&s->mu);
    if (s->dead) {
        pthread_mutex_unlock(&s->mu);
        errno = ENETDOWN;
        return NULL;
    }
    uint32_t id = ++s->next_req;
    pthread_mutex_unlock(&s->mu);
    if (srv_send(s, CTRL, id, 0, json_req, strlen(json_req)) < 0) {
        mark_dead(s, "connection to the bus server lost");
        errno = ENETDOWN;
        return NULL;
    }
    struct timespec dl;
    clock_gettime(CLOCK_REALTIME, &dl);
    dl.tv_sec += 10;
    pthread_mutex_lock(&s->mu);
    while (!(s->reply && s->reply_id == id) && !s->dead) {
        if (pthread_cond_timedwait(&s->cv, &s->mu, &dl) == ETIMEDOUT)
            break;
    }
    char *r = NULL;
    if (s->reply && s->reply_id == id) {
        r = s->reply;
        s->reply = NULL;
    }
    int dead = s->dead;
    pthread_mutex_unlock(&s->mu);
    if (!r)
        errno = dead ? ENETDOWN : ETIMEDOUT;
    return r;
}

/* The server sends this socket every frame (its own echoed, error frames with every class): the
 * socket's filters are applied here, as net/can/raw.c and af_can.c apply them, and its own
 * echoes tell it exactly when its frames leave the transmit queue (at their end of frame). */
static int filter_hit(const struct can_filter *f, canid_t id)
{
    canid_t mask = f->can_mask & ~CAN_ERR_FLAG;
    int inv = !!(f->can_id & CAN_INV_FILTER);
    if ((mask & CAN_EFF_FLAG) && !(f->can_id & CAN_EFF_FLAG))
        mask &= CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG;   /* "SFF only" filters */
    canid_t want = f->can_id & mask & ~CAN_INV_FILTER;
    return ((id & mask) == want) != inv;
}

static int accepts(struct ssock *s, canid_t id)   /* caller holds s->mu */
{
    if (id & CAN_ERR_FLAG)
        return (id & s->err_mask & CAN_ERR_MASK) != 0;
    if (s->join_filters && s->nfilters > 1) {
        for (int i = 0; i < s->nfilters; i++)
            if (!filter_hit(&s->filters[i], id))
                return 0;
        return 1;
    }
    for (int i = 0; i < s->nfilters; i++)
        if (filter_hit(&s->filters[i], id))
            return 1;
    return 0;
}

/* ---- the helper thread: server datagrams -> frames released at their end of frame ---------- */
static void release(struct ssock *s, struct pending *p)
{
    pthread_mutex_lock(&s->mu);
    int deliver;
    if (p->own) {
        if (s->inflight > 0)
            s->inflight--;            /* its end of frame: the slot in the queue is free */
        if (s->own_pending > 0)
            s->own_pending--;
        deliver = recv_own_effective(s) && accepts(s, p->f.can_id);
    } else {
        deliver = accepts(s, p->f.can_id);
    }
    pthread_mutex_unlock(&s->mu);
    s->n_released++;
    if (!deliver)
        return;
    s->n_delivered++;
    struct rec r;
    memset(&r, 0, sizeof r);
    r.f = p->f;
    r.t_ns = p->t_ns;
    r.flags = p->flags;
    r.drops = s->drops;
    if (r_send(s->pfd, &r, sizeof r, MSG_DONTWAIT | MSG_NOSIGNAL) < 0 &&
        (errno == EAGAIN || errno == EWOULDBLOCK || errno == ENOBUFS))
        s->drops++;   /* the program does not read: a full receive buffer drops, as in the kernel */
}

static void on_datagram(struct ssock *s, const char *buf, ssize_t n)
{
    if (n < HDR)
        return;
    struct hdr h;
    memcpy(&h, buf, HDR);
    if (h.type == FRAME && n >= HDR + (ssize_t)sizeof(struct can_frame)) {
        int own = (h.flags & FRAME_OWN) != 0;
        s->n_frames++;
        s->n_own += own;
        if (own) {
            pthread_mutex_lock(&s->mu);
            s->own_pending++;
            pthread_mutex_unlock(&s->mu);
        }
        if (s->p_len == PENDING_MAX) {
            if (own) {
                pthread_mutex_lock(&s->mu);
                s->own_pending--;
                if (s->inflight > 0)
                    s->inflight--;
                pthread_mutex_unlock(&s->mu);
            }
            s->drops++;
            return;
        }
        struct pending *p = &s->pend[(s->p_head + s->p_len) % PENDING_MAX];
        s->p_len++;
        p->t_ns = h.time_ns;
        p->own = own;
        p->flags = own ? (MSG_DONTROUTE | MSG_CONFIRM) : 0;
        memcpy(&p->f, buf + HDR, sizeof p->f);
        return;
    }
    if (h.type == REPLY || h.type == NOTICE) {
        size_t len = (size_t)(n - HDR);
        char *body = malloc(len + 1);
        if (!body)
            return;
        memcpy(body, buf + HDR, len);
        body[len] = 0;
        if (h.type == REPLY) {
            /* a large answer comes in pieces (flag REPLY_MORE on all but the last) */
            if (s->part && s->part_id == h.aux) {
                char *whole = malloc(s->part_len + len + 1);
                if (!whole) {
                    free(body);
                    return;
                }
                memcpy(whole, s->part, s->part_len);
                memcpy(whole + s->part_len, body, len + 1);
                free(body);
                free(s->part);
                s->part = NULL;
                body = whole;
                len += s->part_len;
            }
            if (h.flags & REPLY_MORE) {
                free(s->part);
                s->part = body;
                s->part_len = len;
                s->part_id = h.aux;
                return;
            }
            pthread_mutex_lock(&s->mu);
            free(s->reply);
            s->reply = body;
            s->reply_id = h.aux;
            pthread_cond_broadcast(&s->cv);
            pthread_mutex_unlock(&s->mu);
            return;
        }
        char state[32], err[200];
        pthread_mutex_lock(&s->mu);
        if (json_str(body, "state", state, sizeof state) == 0) {
            int off = !strcmp(state, "bus_off");
            if (off != s->bus_off)
                s->need_sync = 1;     /* bus-off flushed the queue; a restart starts afresh */
            s->bus_off = off;
        }
        if (json_str(body, "error", err, sizeof err) == 0) {
            char reason[32] = "";
            json_str(body, "reason", reason, sizeof reason);
            if (!strcmp(reason, "queue_full") || !strcmp(reason, "bus_off"))
                s->need_sync = 1;     /* that frame never entered the queue (the next write
                                         learns the queue from the server) */
            else
                snprintf(s->pending_error, sizeof s->pending_error, "%s", err);
        }
        pthread_mutex_unlock(&s->mu);
        free(body);
    }
}

static void forward_raw_writes(struct ssock *s)
{
    /* frames written to the descriptor past this library (writev, a raw syscall) arrive here */
    struct can_frame f;
    for (;;) {
        ssize_t n = r_recv(s->pfd, &f, sizeof f, MSG_DONTWAIT);
        if (n <= 0)
            return;
        if (n != sizeof f || f.len > 8 || (f.can_id & CAN_ERR_FLAG))
            continue;
        pthread_mutex_lock(&s->mu);
        s->inflight++;
        pthread_mutex_unlock(&s->mu);
        srv_send(s, SEND, 0, mono_ns() - s->epoch_ns, &f, sizeof f);
    }
}

static void *helper(void *arg)
{
    struct ssock *s = arg;
    prctl(PR_SET_TIMERSLACK, 1000UL, 0, 0, 0);
    char *buf = malloc(MAX_DGRAM);
    int64_t busy_until = 0;
    int app_open = 1;
    if (!buf) {
        mark_dead(s, "out of memory");
        return NULL;
    }
    for (;;) {
        int64_t now = mono_ns();
        while (s->p_len && s->pend[s->p_head].t_ns + s->epoch_ns <= now) {
            release(s, &s->pend[s->p_head]);
            s->p_head = (s->p_head + 1) % PENDING_MAX;
            s->p_len--;
        }
        int64_t left = s->p_len ? s->pend[s->p_head].t_ns + s->epoch_ns - now : -1;
        struct pollfd fds[3] = { { s->srv, POLLIN, 0 }, { app_open ? s->pfd : -1, POLLIN, 0 },
                                 { s->wake, POLLIN, 0 } };
        struct timespec tmo = { 0, 0 }, *tp = NULL;
        int spin = (left >= 0 && left <= g_spin_ns) || now < busy_until;
        if (!spin && left >= 0) {
            int64_t w = left - g_spin_ns;
            tmo.tv_sec = w / 1000000000LL;
            tmo.tv_nsec = w % 1000000000LL;
            tp = &tmo;
        } else if (spin) {
            tp = &tmo;
        }
        int r = ppoll(fds, 3, tp, NULL);
        if (r < 0) {
            if (errno == EINTR)
                continue;
            mark_dead(s, "poll failed");
            break;
        }
        if (r == 0) {
            if (spin)
                sched_yield();   /* under SCHED_FIFO, let others of this priority run */
            continue;
        }
        if (fds[2].revents)
            break;
        if (fds[0].revents) {
            int gone = 0;
            for (;;) {
                ssize_t n = r_recv(s->srv, buf, MAX_DGRAM, MSG_DONTWAIT);
                if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK))
                    break;
                if (n < 0 && errno == EINTR)
                    continue;
                if (n <= 0) {
                    gone = 1;
                    break;
                }
                on_datagram(s, buf, n);
            }
            if (gone) {
                mark_dead(s, "the bus server closed the connection");
                break;
            }
            if (g_busy_ns)
                busy_until = mono_ns() + g_busy_ns;
        }
        if (fds[1].revents & POLLIN)
            forward_raw_writes(s);
        else if (fds[1].revents & (POLLHUP | POLLERR))
            app_open = 0;
    }
    if (s->dead) {
        s->p_len = 0;   /* frames not yet at their end of frame never complete */
        shutdown(s->pfd, SHUT_RDWR);   /* wakes a blocked read/poll: it sees ENETDOWN */
    }
    free(buf);
    return NULL;
}

/* ---- socket / bind / close ----------------------------------------------------------------- */
static const char *prog_name(char *out, size_t n)
{
    extern char *program_invocation_short_name;
    size_t i = 0;
    for (const char *p = program_invocation_short_name; p && *p && i + 1 < n; p++)
        out[i++] = ((*p >= 'a' && *p <= 'z') || (*p >= 'A' && *p <= 'Z') || (*p >= '0' && *p <= '9') ||
                    *p == '_' || *p == '.' || *p == '-') ? *p : '_';
    out[i] = 0;
    return out;
}

int socket(int domain, int type, int protocol)
{
    init();
    if (domain != PF_CAN || (type & 0xff) != SOCK_RAW || protocol != CAN_RAW) {
        if (domain == PF_CAN)
            warnx_("only CAN_RAW sockets are emulated (type %d protocol %d passed to the kernel)",
                   type & 0xff, protocol);
        return r_socket(domain, type, protocol);
    }
    if (g_config_bad) {
        warnx_("socket(PF_CAN) refused: %s", g_config_err);
        errno = EINVAL;
        return -1;
    }
    int sv[2];
    if (socketpair(AF_UNIX, SOCK_SEQPACKET | (type & (SOCK_NONBLOCK | SOCK_CLOEXEC)), 0, sv) < 0)
        return -1;
    fcntl(sv[1], F_SETFL, O_NONBLOCK);
    fcntl(sv[1], F_SETFD, FD_CLOEXEC);
    int wake = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
    struct ssock *s = calloc(1, sizeof *s);
    struct can_filter *f = calloc(1, sizeof *f);
    struct pending *pend = malloc(sizeof(struct pending) * PENDING_MAX);
    if (wake < 0 || !s || !f || !pend || sv[0] >= MAX_FD) {
        int e = (wake < 0 || sv[0] < MAX_FD) ? ENOMEM : EMFILE;
        if (wake >= 0)
            r_close(wake);
        r_close(sv[0]);
        r_close(sv[1]);
        free(s);
        free(f);
        free(pend);
        errno = e;
        return -1;
    }
    /* the receive buffer: records the program has not read yet (a kernel CAN socket holds its
     * rcvbuf's worth, a few hundred frames) */
    int big = 1 << 20;
    if (r_setsockopt(sv[1], SOL_SOCKET, SO_SNDBUFFORCE, &big, sizeof big) < 0)
        r_setsockopt(sv[1], SOL_SOCKET, SO_SNDBUF, &big, sizeof big);
    s->fd = sv[0];
    s->refs = 1;
    s->pfd = sv[1];
    s->srv = -1;
    s->wake = wake;
    s->pid = getpid();
    pthread_mutex_init(&s->mu, NULL);
    pthread_cond_init(&s->cv, NULL);
    s->filters = f;            /* kernel default: one filter {0, 0}, everything passes */
    s->nfilters = 1;
    s->err_mask = 0;           /* kernel default: no error frames */
    s->loopback = 1;
    s->pend = pend;
    __atomic_store_n(&g_socks[s->fd], s, __ATOMIC_RELEASE);
    return s->fd;
}

static int connect_bus(struct ssock *s, int idx)
{
    const struct iface *ifc = &g_if[idx];
    char dir[400];
    if (socket_dir(dir, sizeof dir) < 0) {
        errno = EACCES;
        return -1;
    }
    struct sockaddr_un sa;
    memset(&sa, 0, sizeof sa);
    sa.sun_family = AF_UNIX;
    if ((size_t)snprintf(sa.sun_path, sizeof sa.sun_path, "%s/%s.sock", dir, ifc->channel) >= sizeof sa.sun_path) {
        warnx_("bus socket path %s/%s.sock is too long", dir, ifc->channel);
        errno = ENAMETOOLONG;
        return -1;
    }
    int c = r_socket(AF_UNIX, SOCK_SEQPACKET | SOCK_CLOEXEC, 0);
    if (c < 0)
        return -1;
    if (r_connect(c, (struct sockaddr *)&sa, sizeof sa) < 0) {
        warnx_("%s: no bus server on channel '%s' (%s: %s); start one with `m03 can-bus --channel %s "
               "--clock realtime`", ifc->name, ifc->channel, sa.sun_path, strerror(errno), ifc->channel);
        r_close(c);
        errno = ENETDOWN;
        return -1;
    }
    s->srv = c;
    char name[64], hello[600], q[32];
    prog_name(name, sizeof name);
    if (g_txq)
        snprintf(q, sizeof q, "%d", g_txq);
    else
        snprintf(q, sizeof q, "null");
    snprintf(hello, sizeof hello,
             "{\"version\":%d,\"name\":\"%s:%d:%s\",\"pid\":%d,\"receive_own_messages\":%s,"
             "\"filters\":%s,\"err_mask\":%u,\"tx_queue_len\":%s,\"control_only\":false,\"restart_ms\":0}",
             PROTOCOL_VERSION, name, (int)getpid(), ifc->name, (int)getpid(), "true", "[[0,0]]",
             (unsigned)CAN_ERR_MASK, q);
    if (srv_send(s, HELLO, 0, 0, hello, strlen(hello)) < 0)
        goto lost;
    char *buf = malloc(65536);
    if (!buf)
        goto lost;
    int64_t end = mono_ns() + 10000000000LL;
    for (;;) {
        int64_t left = end - mono_ns();
        struct pollfd p = { c, POLLIN, 0 };
        if (left <= 0 || poll(&p, 1, (int)(left / 1000000) + 1) == 0) {
            free(buf);
            warnx_("%s: no answer from the bus server of channel '%s'", ifc->name, ifc->channel);
            r_close(c);
            s->srv = -1;
            errno = ETIMEDOUT;
            return -1;
        }
        ssize_t n = r_recv(c, buf, 65535, 0);
        if (n < 0 && errno == EINTR)
            continue;
        if (n < HDR) {
            free(buf);
            goto lost;
        }
        buf[n] = 0;
        char *body = buf + HDR;
        if (buf[0] == NOTICE) {
            char err[240];
            if (json_str(body, "error", err, sizeof err) == 0) {
                warnx_("%s: bus server of channel '%s' refused the join: %s", ifc->name, ifc->channel, err);
                free(buf);
                r_close(c);
                s->srv = -1;
                errno = EPROTO;
                return -1;
            }
            continue;
        }
        if (buf[0] != WELCOME)
            continue;
        long long v;
        char clk[32] = "";
        const char *cfg = json_top(body, "config");
        if (cfg)
            json_str(cfg, "clock", clk, sizeof clk);
        if (strcmp(clk, "realtime")) {
            warnx_("%s: the bus of channel '%s' runs a %s clock; programs that sleep on the wall clock "
                   "need a realtime bus (`m03 can-bus --channel %s --clock realtime`)",
                   ifc->name, ifc->channel, *clk ? clk : "unknown", ifc->channel);
            free(buf);
            srv_send(s, BYE, 0, 0, NULL, 0);
            r_close(c);
            s->srv = -1;
            errno = EOPNOTSUPP;
            return -1;
        }
        if (json_int(body, "epoch_ns", &v) == 0)
            s->epoch_ns = v;
        s->tx_queue_len = json_int(body, "tx_queue_len", &v) == 0 ? (int)v : 10;
        char st[32];
        if (json_str(body, "state", st, sizeof st) == 0)
            s->bus_off = !strcmp(st, "bus_off");
        free(buf);
        return 0;
    }
lost:
    warnx_("%s: the bus server of channel '%s' closed the connection during the join", ifc->name, ifc->channel);
    r_close(c);
    s->srv = -1;
    errno = ENETDOWN;
    return -1;
}

static int resolve_ifindex(int ifindex)
{
    if (ifindex == 0) {
        if (g_nif == 1)
            return 0;
        warnx_("binding to all interfaces (ifindex 0) needs exactly one mapped interface, %d are "
               "mapped; bind to one of them", g_nif);
        errno = EINVAL;
        return -1;
    }
    int i = iface_by_index(ifindex);
    if (i < 0) {
        errno = ENODEV;
        return -1;
    }
    return i;
}

int bind(int fd, const struct sockaddr *addr, socklen_t len)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_bind(fd, addr, len);
    if (!addr || len < (socklen_t)(offsetof(struct sockaddr_can, can_addr)) || addr->sa_family != AF_CAN) {
        errno = EINVAL;
        return -1;
    }
    const struct sockaddr_can *a = (const struct sockaddr_can *)addr;
    int idx = resolve_ifindex(a->can_ifindex);
    if (idx < 0)
        return -1;
    if (s->ifindex) {
        if (s->ifindex == IFINDEX_BASE + idx)
            return 0;
        warnx_("re-binding a CAN socket to another interface is not emulated");
        errno = EINVAL;
        return -1;
    }
    if (connect_bus(s, idx) < 0)
        return -1;
    sigset_t all, old;
    sigfillset(&all);
    pthread_sigmask(SIG_SETMASK, &all, &old);   /* the helper thread takes no signals */
    int e = pthread_create(&s->thr, NULL, helper, s);
    pthread_sigmask(SIG_SETMASK, &old, NULL);
    if (e) {
        r_close(s->srv);
        s->srv = -1;
        errno = e;
        return -1;
    }
    s->thr_started = 1;
    s->ifindex = IFINDEX_BASE + idx;
    return 0;
}

int connect(int fd, const struct sockaddr *addr, socklen_t len)
{
    init();
    if (lookup(fd)) {
        errno = EOPNOTSUPP;   /* as CAN_RAW */
        return -1;
    }
    return r_connect(fd, addr, len);
}

/* Leave the bus so that frames still queued go out, as from a closed SocketCAN socket: BYE,
 * then end our direction only, and wait until the server has read both (it closes its end).
 * Closing outright could let the server see the connection fail (on a frame it sends us) before
 * it has read the BYE, and drop the queue as a dead member's. ``reader``: this thread may read
 * the connection (the helper thread has stopped); else wait for the helper to see the end. */
static void leave(struct ssock *s, int reader)
{
    if (srv_send(s, BYE, 0, 0, NULL, 0) < 0)
        return;
    shutdown(s->srv, SHUT_WR);
    int64_t end = mono_ns() + 2000000000LL;
    if (!reader) {
        struct timespec dl;
        clock_gettime(CLOCK_REALTIME, &dl);
        dl.tv_sec += 2;
        pthread_mutex_lock(&s->mu);
        while (!s->dead)
            if (pthread_cond_timedwait(&s->cv, &s->mu, &dl) == ETIMEDOUT)
                break;
        pthread_mutex_unlock(&s->mu);
        return;
    }
    char buf[4096];
    for (;;) {
        int64_t left = end - mono_ns();
        struct pollfd p = { s->srv, POLLIN, 0 };
        if (left <= 0 || poll(&p, 1, (int)(left / 1000000) + 1) <= 0)
            return;
        ssize_t n = r_recv(s->srv, buf, sizeof buf, MSG_DONTWAIT);
        if (n == 0 || (n < 0 && errno != EAGAIN && errno != EINTR))
            return;
    }
}

static pthread_mutex_t g_refs = PTHREAD_MUTEX_INITIALIZER;

static void teardown(struct ssock *s, int fd);

/* fd no longer names s: the last descriptor of the socket leaves the bus */
static void forget(int fd)
{
    struct ssock *s = (fd >= 0 && fd < MAX_FD) ? __atomic_load_n(&g_socks[fd], __ATOMIC_ACQUIRE) : NULL;
    if (!s)
        return;
    __atomic_store_n(&g_socks[fd], NULL, __ATOMIC_RELEASE);
    if (s->pid != getpid())
        return;                 /* a forked child: the parent's helper thread is not ours */
    pthread_mutex_lock(&g_refs);
    int last = --s->refs == 0;
    pthread_mutex_unlock(&g_refs);
    if (last)
        teardown(s, fd);
}

static int adopt(int oldfd, int newfd)
{
    struct ssock *s = lookup(oldfd);
    if (!s || newfd < 0)
        return newfd;
    if (newfd >= MAX_FD) {
        r_close(newfd);
        errno = EMFILE;
        return -1;
    }
    pthread_mutex_lock(&g_refs);
    s->refs++;
    pthread_mutex_unlock(&g_refs);
    __atomic_store_n(&g_socks[newfd], s, __ATOMIC_RELEASE);
    return newfd;
}

int dup(int fd)
{
    init();
    return adopt(fd, r_dup(fd));
}

int dup2(int fd, int newfd)
{
    init();
    if (fd == newfd)
        return r_dup2(fd, newfd);
    forget(newfd);              /* dup2 closes what newfd was */
    return adopt(fd, r_dup2(fd, newfd));
}

int dup3(int fd, int newfd, int flags)
{
    init();
    if (fd != newfd)
        forget(newfd);
    return adopt(fd, r_dup3(fd, newfd, flags));
}

static int fcntl_common(int (*real)(int, int, ...), int fd, int cmd, va_list ap)
{
    /* every fcntl argument is an int, a long or a pointer: pass one machine word on */
    void *arg = va_arg(ap, void *);
    int r = real(fd, cmd, arg);
    if ((cmd == F_DUPFD || cmd == F_DUPFD_CLOEXEC) && r >= 0)
        return adopt(fd, r);
    return r;
}

int fcntl(int fd, int cmd, ...)
{
    init();
    va_list ap;
    va_start(ap, cmd);
    int r = fcntl_common(r_fcntl, fd, cmd, ap);
    va_end(ap);
    return r;
}

int fcntl64(int fd, int cmd, ...)
{
    init();
    va_list ap;
    va_start(ap, cmd);
    int r = fcntl_common(r_fcntl64 ? r_fcntl64 : r_fcntl, fd, cmd, ap);
    va_end(ap);
    return r;
}

int close(int fd)
{
    init();
    struct ssock *s = (fd >= 0 && fd < MAX_FD) ? __atomic_load_n(&g_socks[fd], __ATOMIC_ACQUIRE) : NULL;
    if (!s)
        return r_close(fd);
    forget(fd);
    return r_close(fd);
}

static void teardown(struct ssock *s, int fd)
{
    if (s->thr_started) {
        uint64_t one = 1;
        if (r_write(s->wake, &one, sizeof one) < 0) { /* cannot happen: eventfd */ }
        pthread_join(s->thr, NULL);
    }
    if (s->srv >= 0) {
        if (!s->dead)
            leave(s, 1);
        r_close(s->srv);
        s->srv = -1;
    }
    if (getenv("M03_CAN_DEBUG"))
        dprintf(2, "m03-socketcan: fd %d: %llu frames from the server (%llu own), %llu released, "
                "%llu to the program, %u dropped, %d pending, inflight %d\n", fd,
                (unsigned long long)s->n_frames, (unsigned long long)s->n_own,
                (unsigned long long)s->n_released, (unsigned long long)s->n_delivered, s->drops,
                s->p_len, s->inflight);
    r_close(s->pfd);
    r_close(s->wake);
    free(s->pend);
    s->pend = NULL;
    /* the struct itself stays allocated: another thread may still be inside a call on fd */
    s->dead = 1;
}

__attribute__((destructor)) static void at_exit_bye(void)
{
    /* a program that exits without closing: its queued frames still go out, as from a socket
     * the kernel closes at exit (a killed program's are dropped: the server counts member_gone) */
    pid_t me = getpid();
    for (int fd = 0; fd < MAX_FD; fd++) {
        struct ssock *s = __atomic_load_n(&g_socks[fd], __ATOMIC_ACQUIRE);
        if (s && s->pid == me && s->srv >= 0 && !s->dead && s->thr_started)
            leave(s, 0);
    }
}

/* ---- sending ------------------------------------------------------------------------------- */
static int sync_tx(struct ssock *s)
{
    char *r = request(s, "{\"op\":\"tx_status\"}");
    if (!r)
        return -1;
    const char *res = json_top(r, "result");
    long long queued;
    char st[32] = "";
    if (!res || json_int(res, "queued", &queued)) {
        free(r);
        errno = EIO;
        return -1;
    }
    json_str(res, "state", st, sizeof st);
    pthread_mutex_lock(&s->mu);
    /* the on-wire frame's echo may be here already, pending: it is counted off at its release */
    s->inflight = (int)queued - s->own_pending;
    if (s->inflight < 0)
        s->inflight = 0;
    s->need_sync = 0;
    if (*st)
        s->bus_off = !strcmp(st, "bus_off");
    pthread_mutex_unlock(&s->mu);
    free(r);
    return 0;
}


static pthread_mutex_t g_tx = PTHREAD_MUTEX_INITIALIZER;   /* one sender at a time per process */

static ssize_t do_send(struct ssock *s, const void *buf, size_t len, int dest_ifindex)
{
    if (len == CANFD_MTU && !s->fd_frames) {
        errno = EINVAL;
        return -1;
    }
    if (len != CAN_MTU) {
        errno = EINVAL;
        return -1;
    }
    if (dest_ifindex && dest_ifindex != s->ifindex) {
        if (iface_by_index(dest_ifindex) < 0) {
            errno = ENODEV;
            return -1;
        }
        warnx_("sending to an interface other than the bound one is not emulated");
        errno = EINVAL;
        return -1;
    }
    if (!s->ifindex) {
        errno = ENXIO;   /* as CAN_RAW: an unbound socket has no device to send on */
        return -1;
    }
    struct can_frame f;
    memcpy(&f, buf, sizeof f);
    if (f.len > 8) {
        errno = EINVAL;
        return -1;
    }
    if (f.can_id & CAN_ERR_FLAG) {
        warnx_("%s: error frames cannot be transmitted on the emulated bus", g_if[s->ifindex - IFINDEX_BASE].name);
        errno = EINVAL;
        return -1;
    }
    uint32_t ident = f.can_id & ~(CAN_EFF_FLAG | CAN_RTR_FLAG);
    if (ident > ((f.can_id & CAN_EFF_FLAG) ? CAN_EFF_MASK : CAN_SFF_MASK)) {
        warnx_("can_id 0x%X out of range for a %s frame", ident, (f.can_id & CAN_EFF_FLAG) ? "29-bit" : "11-bit");
        errno = EINVAL;
        return -1;
    }
    f.__pad = f.__res0 = 0;
    f.len8_dlc = 0;
    if (f.can_id & CAN_RTR_FLAG)
        memset(f.data, 0, 8);
    else
        memset(f.data + f.len, 0, 8 - f.len);
    pthread_mutex_lock(&g_tx);
    pthread_mutex_lock(&s->mu);
    if (s->dead) {
        pthread_mutex_unlock(&s->mu);
        pthread_mutex_unlock(&g_tx);
        errno = ENETDOWN;
        return -1;
    }
    if (s->pending_error[0]) {
        warnx_("the bus rejected an earlier frame of this socket: %s", s->pending_error);
        int e = EINVAL;   /* a frame the server could not take (invalid, malformed) */
        s->pending_error[0] = 0;
        pthread_mutex_unlock(&s->mu);
        pthread_mutex_unlock(&g_tx);
        errno = e;
        return -1;
    }
    int sync = s->need_sync;
    pthread_mutex_unlock(&s->mu);
    if (sync && sync_tx(s) < 0) {
        int e = errno;
        pthread_mutex_unlock(&g_tx);
        errno = e;
        return -1;
    }
    pthread_mutex_lock(&s->mu);
    int full = s->inflight >= s->tx_queue_len || s->bus_off;
    pthread_mutex_unlock(&s->mu);
    if (full) {
        pthread_mutex_unlock(&g_tx);
        errno = ENOBUFS;   /* a full transmit queue (or a bus-off controller), as SocketCAN */
        return -1;
    }
    pthread_mutex_lock(&s->mu);
    int rc = srv_send(s, SEND, 0, mono_ns() - s->epoch_ns, &f, sizeof f);
    if (rc == 0)
        s->inflight++;
    pthread_mutex_unlock(&s->mu);
    pthread_mutex_unlock(&g_tx);
    if (rc < 0) {
        mark_dead(s, "the bus server closed the connection");
        errno = ENETDOWN;
        return -1;
    }
    return CAN_MTU;
}

static int addr_ifindex(const struct sockaddr *a, socklen_t len, int *out)
{
    *out = 0;
    if (!a)
        return 0;
    if (len < (socklen_t)offsetof(struct sockaddr_can, can_addr) || a->sa_family != AF_CAN) {
        errno = EINVAL;
        return -1;
    }
    *out = ((const struct sockaddr_can *)a)->can_ifindex;
    return 0;
}

ssize_t write(int fd, const void *buf, size_t n)
{
    struct ssock *s = lookup(fd);
    if (!s) {
        REAL(write);
        return r_write(fd, buf, n);
    }
    return do_send(s, buf, n, 0);
}

ssize_t send(int fd, const void *buf, size_t n, int flags)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_send(fd, buf, n, flags);
    return do_send(s, buf, n, 0);
}

ssize_t sendto(int fd, const void *buf, size_t n, int flags, const struct sockaddr *a, socklen_t al)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_sendto(fd, buf, n, flags, a, al);
    int idx;
    if (addr_ifindex(a, al, &idx) < 0)
        return -1;
    return do_send(s, buf, n, idx);
}

ssize_t sendmsg(int fd, const struct msghdr *msg, int flags)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_sendmsg(fd, msg, flags);
    int idx;
    if (addr_ifindex(msg->msg_name, msg->msg_namelen, &idx) < 0)
        return -1;
    char buf[CANFD_MTU];
    size_t total = 0;
    for (size_t i = 0; i < (size_t)msg->msg_iovlen; i++) {
        size_t l = msg->msg_iov[i].iov_len;
        if (total + l > sizeof buf) {
            errno = EINVAL;
            return -1;
        }
        memcpy(buf + total, msg->msg_iov[i].iov_base, l);
        total += l;
    }
    return do_send(s, buf, total, idx);
}

/* ---- receiving ----------------------------------------------------------------------------- */
static int64_t stamp_ns(struct ssock *s, int64_t t_bus)
{
    return g_ts_bus ? t_bus : t_bus + s->epoch_ns + g_wall_minus_mono;
}

static ssize_t do_recv(struct ssock *s, int fd, void *buf, size_t len, int flags, struct rec *r, int *trunc)
{
    if (flags & MSG_ERRQUEUE) {
        errno = EAGAIN;
        return -1;
    }
    ssize_t n;
    for (;;) {
        n = r_recv(fd, r, sizeof *r, flags & (MSG_DONTWAIT | MSG_PEEK));
        if (n == 0 && !s->dead && !s->thr_started)
            continue;   /* cannot happen: the shim end is open until close() */
        break;
    }
    if (n < 0)
        return -1;
    if (n == 0) {
        errno = ENETDOWN;   /* the bus server went away (the interface is down) */
        return -1;
    }
    if (n != (ssize_t)sizeof *r) {
        errno = EIO;
        return -1;
    }
    size_t c = len < CAN_MTU ? len : CAN_MTU;
    memcpy(buf, &r->f, c);
    if (trunc)
        *trunc = c < CAN_MTU;
    if (!(flags & MSG_PEEK)) {
        s->last_ts_ns = stamp_ns(s, r->t_ns);
        s->have_last_ts = 1;
    }
    return (flags & MSG_TRUNC) ? (ssize_t)CAN_MTU : (ssize_t)c;
}

ssize_t read(int fd, void *buf, size_t n)
{
    struct ssock *s = lookup(fd);
    if (!s) {
        REAL(read);
        return r_read(fd, buf, n);
    }
    struct rec r;
    return do_recv(s, fd, buf, n, 0, &r, NULL);
}

ssize_t __read_chk(int fd, void *buf, size_t n, size_t buflen)
{
    struct ssock *s = lookup(fd);
    if (!s) {
        if (!r_read_chk)
            load_real();
        return r_read_chk(fd, buf, n, buflen);
    }
    struct rec r;
    return do_recv(s, fd, buf, n < buflen ? n : buflen, 0, &r, NULL);
}

ssize_t recv(int fd, void *buf, size_t n, int flags)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_recv(fd, buf, n, flags);
    struct rec r;
    return do_recv(s, fd, buf, n, flags, &r, NULL);
}

ssize_t __recv_chk(int fd, void *buf, size_t n, size_t buflen, int flags)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_recv_chk(fd, buf, n, buflen, flags);
    struct rec r;
    return do_recv(s, fd, buf, n < buflen ? n : buflen, flags, &r, NULL);
}

static void fill_addr(struct ssock *s, struct sockaddr *a, socklen_t *al)
{
    if (!a || !al)
        return;
    struct sockaddr_can sc;
    memset(&sc, 0, sizeof sc);
    sc.can_family = AF_CAN;
    sc.can_ifindex = s->ifindex;
    socklen_t c = *al < (socklen_t)sizeof sc ? *al : (socklen_t)sizeof sc;
    memcpy(a, &sc, c);
    *al = sizeof sc;
}

ssize_t recvfrom(int fd, void *buf, size_t n, int flags, struct sockaddr *a, socklen_t *al)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_recvfrom(fd, buf, n, flags, a, al);
    struct rec r;
    ssize_t k = do_recv(s, fd, buf, n, flags, &r, NULL);
    if (k >= 0)
        fill_addr(s, a, al);
    return k;
}

ssize_t __recvfrom_chk(int fd, void *buf, size_t n, size_t buflen, int flags, struct sockaddr *a, socklen_t *al)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_recvfrom_chk(fd, buf, n, buflen, flags, a, al);
    struct rec r;
    ssize_t k = do_recv(s, fd, buf, n < buflen ? n : buflen, flags, &r, NULL);
    if (k >= 0)
        fill_addr(s, a, al);
    return k;
}

static void add_cmsg(struct msghdr *m, size_t *off, int level, int type, const void *data, size_t len)
{
    if (!m->msg_control || *off + CMSG_LEN(len) > m->msg_controllen) {
        m->msg_flags |= MSG_CTRUNC;
        return;
    }
    struct cmsghdr *c = (struct cmsghdr *)((char *)m->msg_control + *off);
    c->cmsg_len = CMSG_LEN(len);
    c->cmsg_level = level;
    c->cmsg_type = type;
    memcpy(CMSG_DATA(c), data, len);
    size_t sp = CMSG_SPACE(len);
    *off += (*off + sp <= m->msg_controllen) ? sp : m->msg_controllen - *off;
}

ssize_t recvmsg(int fd, struct msghdr *msg, int flags)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_recvmsg(fd, msg, flags);
    struct rec r;
    char frame[CAN_MTU];
    int trunc = 0;
    size_t cap = 0;
    for (size_t i = 0; i < (size_t)msg->msg_iovlen; i++)
        cap += msg->msg_iov[i].iov_len;
    ssize_t k = do_recv(s, fd, frame, cap, flags & ~MSG_TRUNC, &r, &trunc);
    if (k < 0)
        return -1;
    size_t done = 0;
    for (size_t i = 0; i < (size_t)msg->msg_iovlen && done < (size_t)k; i++) {
        size_t l = msg->msg_iov[i].iov_len;
        if (l > (size_t)k - done)
            l = (size_t)k - done;
        memcpy(msg->msg_iov[i].iov_base, frame + done, l);
        done += l;
    }
    msg->msg_flags = (int)r.flags | (trunc ? MSG_TRUNC : 0);
    if (msg->msg_name) {
        socklen_t al = msg->msg_namelen;
        fill_addr(s, msg->msg_name, &al);
        msg->msg_namelen = al;
    } else {
        msg->msg_namelen = 0;
    }
    size_t off = 0;
    int64_t t = stamp_ns(s, r.t_ns);
    if (s->ts == 2 || s->ts == 4) {
        struct timespec ts = { t / 1000000000LL, t % 1000000000LL };
        add_cmsg(msg, &off, SOL_SOCKET, s->ts == 2 ? SO_TIMESTAMPNS_OLD : SO_TIMESTAMPNS_NEW, &ts, sizeof ts);
    } else if (s->ts == 1 || s->ts == 3) {
        struct timeval tv = { t / 1000000000LL, (t % 1000000000LL) / 1000 };
        add_cmsg(msg, &off, SOL_SOCKET, s->ts == 1 ? SO_TIMESTAMP_OLD : SO_TIMESTAMP_NEW, &tv, sizeof tv);
    }
    if (s->rxq_ovfl) {
        uint32_t d = r.drops;
        add_cmsg(msg, &off, SOL_SOCKET, SO_RXQ_OVFL, &d, sizeof d);
    }
    if (msg->msg_control)
        msg->msg_controllen = off;
    return (flags & MSG_TRUNC) ? (ssize_t)CAN_MTU : k;
}

ssize_t readv(int fd, const struct iovec *iov, int n)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_readv(fd, iov, n);
    struct msghdr m = { .msg_iov = (struct iovec *)iov, .msg_iovlen = (size_t)(n < 0 ? 0 : n) };
    return recvmsg(fd, &m, 0);
}

ssize_t writev(int fd, const struct iovec *iov, int n)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_writev(fd, iov, n);
    struct msghdr m = { .msg_iov = (struct iovec *)iov, .msg_iovlen = (size_t)(n < 0 ? 0 : n) };
    return sendmsg(fd, &m, 0);
}

int sendmmsg(int fd, struct mmsghdr *v, unsigned int n, int flags)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_sendmmsg(fd, v, n, flags);
    unsigned int i;
    for (i = 0; i < n; i++) {
        ssize_t k = sendmsg(fd, &v[i].msg_hdr, flags);
        if (k < 0)
            return i ? (int)i : -1;   /* as the kernel: the count so far, else the error */
        v[i].msg_len = (unsigned int)k;
    }
    return (int)i;
}

int recvmmsg(int fd, struct mmsghdr *v, unsigned int n, int flags, struct timespec *timeout)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_recvmmsg(fd, v, n, flags, timeout);
    /* the first as asked (blocking unless MSG_DONTWAIT), the rest only if already there; with
     * MSG_WAITFORONE that is the kernel's behaviour too; a timeout is not emulated */
    unsigned int i;
    for (i = 0; i < n; i++) {
        int f = (flags & ~MSG_WAITFORONE) | (i ? MSG_DONTWAIT : 0);
        ssize_t k = recvmsg(fd, &v[i].msg_hdr, f);
        if (k < 0) {
            if (i)
                break;
            return -1;
        }
        v[i].msg_len = (unsigned int)k;
    }
    return (int)i;
}

/* ---- socket options ------------------------------------------------------------------------ */
static int get_int(const void *v, socklen_t len, int *out)
{
    if (!v || len < (socklen_t)sizeof(int)) {
        errno = EINVAL;
        return -1;
    }
    memcpy(out, v, sizeof(int));
    return 0;
}

int setsockopt(int fd, int level, int opt, const void *val, socklen_t len)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_setsockopt(fd, level, opt, val, len);
    int v;
    if (level == SOL_CAN_RAW) {
        switch (opt) {
        case CAN_RAW_FILTER: {
            if (len % sizeof(struct can_filter) || len / sizeof(struct can_filter) > MAX_FILTERS ||
                (len && !val)) {
                errno = EINVAL;
                return -1;
            }
            int n = len / sizeof(struct can_filter);
            struct can_filter *nf = calloc(n ? n : 1, sizeof *nf);
            if (!nf) {
                errno = ENOMEM;
                return -1;
            }
            memcpy(nf, val, len);
            pthread_mutex_lock(&s->mu);
            struct can_filter *old = s->filters;
            s->filters = nf;
            s->nfilters = n;
            pthread_mutex_unlock(&s->mu);
            free(old);
            return 0;
        }
        case CAN_RAW_ERR_FILTER: {
            can_err_mask_t m;
            if (!val || len != sizeof m) {
                errno = EINVAL;
                return -1;
            }
            memcpy(&m, val, sizeof m);
            s->err_mask = m & CAN_ERR_MASK;
            return 0;
        }
        case CAN_RAW_LOOPBACK:
        case CAN_RAW_RECV_OWN_MSGS:
            if (get_int(val, len, &v) < 0)
                return -1;
            if (opt == CAN_RAW_LOOPBACK)
                s->loopback = !!v;
            else
                s->recv_own = !!v;
            return 0;
        case CAN_RAW_FD_FRAMES:
        case CAN_RAW_XL_FRAMES:
            if (get_int(val, len, &v) < 0)
                return -1;
            if (v) {
                static int told;
                if (!told++)
                    warnx_("CAN FD/XL frames refused: the emulated bus carries classical CAN only");
                errno = EOPNOTSUPP;
                return -1;
            }
            return 0;
        case CAN_RAW_JOIN_FILTERS:
            if (get_int(val, len, &v) < 0)
                return -1;
            s->join_filters = !!v;
            return 0;
        default:
            errno = ENOPROTOOPT;
            return -1;
        }
    }
    if (level == SOL_SOCKET) {
        switch (opt) {
        case SO_TIMESTAMP_OLD:
        case SO_TIMESTAMPNS_OLD:
        case SO_TIMESTAMP_NEW:
        case SO_TIMESTAMPNS_NEW:
            if (get_int(val, len, &v) < 0)
                return -1;
            if (!v) {
                /* turning off the other resolution leaves a set one alone, as the kernel */
                int mine = opt == SO_TIMESTAMP_OLD ? 1 : opt == SO_TIMESTAMPNS_OLD ? 2 : opt == SO_TIMESTAMP_NEW ? 3 : 4;
                if (s->ts == mine || ((mine == 1 || mine == 3) && s->ts))
                    s->ts = 0;
                return 0;
            }
            s->ts = opt == SO_TIMESTAMP_OLD ? 1 : opt == SO_TIMESTAMPNS_OLD ? 2 : opt == SO_TIMESTAMP_NEW ? 3 : 4;
            return 0;
        case SO_TIMESTAMPING:
            warnx_("SO_TIMESTAMPING (hardware timestamps) is not emulated; use SO_TIMESTAMP(NS)");
            errno = ENOPROTOOPT;
            return -1;
        case SO_RXQ_OVFL:
            if (get_int(val, len, &v) < 0)
                return -1;
            s->rxq_ovfl = !!v;
            return 0;
        case SO_RCVBUF:
        case SO_RCVBUFFORCE:
            /* unread frames are held in the shim end's send buffer */
            r_setsockopt(s->pfd, SOL_SOCKET, opt == SO_RCVBUF ? SO_SNDBUF : SO_SNDBUFFORCE, val, len);
            return r_setsockopt(fd, level, opt, val, len);
        default:
            return r_setsockopt(fd, level, opt, val, len);
        }
    }
    return r_setsockopt(fd, level, opt, val, len);
}

static int put_opt(void *val, socklen_t *len, const void *data, socklen_t n)
{
    if (!val || !len) {
        errno = EFAULT;
        return -1;
    }
    socklen_t c = *len < n ? *len : n;
    memcpy(val, data, c);
    *len = c;
    return 0;
}

int getsockopt(int fd, int level, int opt, void *val, socklen_t *len)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_getsockopt(fd, level, opt, val, len);
    int v;
    if (level == SOL_CAN_RAW) {
        switch (opt) {
        case CAN_RAW_FILTER: {
            socklen_t need = s->nfilters * sizeof(struct can_filter);
            if (!len) {
                errno = EFAULT;
                return -1;
            }
            if (*len < need) {
                *len = need;
                errno = ERANGE;
                return -1;
            }
            if (need)
                memcpy(val, s->filters, need);
            *len = need;
            return 0;
        }
        case CAN_RAW_ERR_FILTER: return put_opt(val, len, &s->err_mask, sizeof s->err_mask);
        case CAN_RAW_LOOPBACK: v = s->loopback; break;
        case CAN_RAW_RECV_OWN_MSGS: v = s->recv_own; break;
        case CAN_RAW_FD_FRAMES: v = 0; break;
        case CAN_RAW_JOIN_FILTERS: v = s->join_filters; break;
        default:
            errno = ENOPROTOOPT;
            return -1;
        }
        return put_opt(val, len, &v, sizeof v);
    }
    if (level == SOL_SOCKET) {
        switch (opt) {
        case SO_DOMAIN: v = AF_CAN; break;
        case SO_TYPE: v = SOCK_RAW; break;
        case SO_PROTOCOL: v = CAN_RAW; break;
        case SO_TIMESTAMP_OLD: v = s->ts == 1; break;
        case SO_TIMESTAMPNS_OLD: v = s->ts == 2; break;
        case SO_RXQ_OVFL: v = s->rxq_ovfl; break;
        default:
            return r_getsockopt(fd, level, opt, val, len);
        }
        return put_opt(val, len, &v, sizeof v);
    }
    return r_getsockopt(fd, level, opt, val, len);
}

int getsockname(int fd, struct sockaddr *a, socklen_t *al)
{
    init();
    struct ssock *s = lookup(fd);
    if (!s)
        return r_getsockname(fd, a, al);
    fill_addr(s, a, al);
    return 0;
}

/* ---- interface names and indices ----------------------------------------------------------- */
unsigned int if_nametoindex(const char *name)
{
    init();
    int i = name ? iface_by_name(name) : -1;
    if (i >= 0)
        return IFINDEX_BASE + i;
    return r_if_nametoindex(name);
}

char *if_indextoname(unsigned int idx, char buf[IFNAMSIZ])
{
    init();
    int i = iface_by_index((int)idx);
    if (i >= 0) {
        snprintf(buf, IFNAMSIZ, "%s", g_if[i].name);
        return buf;
    }
    return r_if_indextoname(idx, buf);
}

int ioctl(int fd, unsigned long req, ...)
{
    va_list ap;
    va_start(ap, req);
    void *arg = va_arg(ap, void *);
    va_end(ap);
    init();
    struct ssock *s = lookup(fd);
    struct ifreq *ifr = arg;
    int i;
    switch (req) {
    case SIOCGIFINDEX:
        if (ifr && (i = iface_by_name(ifr->ifr_name)) >= 0) {
            ifr->ifr_ifindex = IFINDEX_BASE + i;
            return 0;
        }
        if (s) {
            errno = ENODEV;
            return -1;
        }
        break;
    case SIOCGIFNAME:
        if (ifr && (i = iface_by_index(ifr->ifr_ifindex)) >= 0) {
            snprintf(ifr->ifr_name, IFNAMSIZ, "%s", g_if[i].name);
            return 0;
        }
        if (s) {
            errno = ENODEV;
            return -1;
        }
        break;
    case SIOCGIFMTU:
        if (ifr && iface_by_name(ifr->ifr_name) >= 0) {
            ifr->ifr_mtu = CAN_MTU;
            return 0;
        }
        break;
    case SIOCGIFFLAGS:
        if (ifr && iface_by_name(ifr->ifr_name) >= 0) {
            ifr->ifr_flags = IFF_UP | IFF_RUNNING | IFF_NOARP;
            return 0;
        }
        break;
    case SIOCGSTAMP_OLD:
    case SIOCGSTAMPNS_OLD:
        if (s) {
            if (!s->have_last_ts) {
                errno = ENOENT;
                return -1;
            }
            int64_t t = s->last_ts_ns;
            if (req == SIOCGSTAMP_OLD) {
                struct timeval tv = { t / 1000000000LL, (t % 1000000000LL) / 1000 };
                memcpy(arg, &tv, sizeof tv);
            } else {
                struct timespec ts = { t / 1000000000LL, t % 1000000000LL };
                memcpy(arg, &ts, sizeof ts);
            }
            return 0;
        }
        break;
    default:
        break;
    }
    return r_ioctl(fd, req, arg);
}
