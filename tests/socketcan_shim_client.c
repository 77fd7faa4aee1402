/* A plain SocketCAN program (nothing project-specific in it) for the preload library's tests:
 *
 *   client mit IFACE CYCLES PERIOD_US NMOTORS   MIT-mode client: every period, a zero-torque
 *        impedance command to motors 1..NMOTORS (after one warm-up round), then every reply
 *        that comes (SO_TIMESTAMPNS) until the next period; prints "cycle K START_MONO_NS" per
 *        period, "reply CYCLE MOTOR TS_NS RECV_MONO_NS" per reply, then "sent N" and
 *        "replies N" (every reply, up to 1 s after the last period)
 *   client burst IFACE N close|kill             N frames 0x321 back to back, then close()
 *        (queued frames still go out) or SIGKILL (queued frames are lost); prints
 *        "accepted A enobufs E"
 *   client block IFACE                          prints "ready", blocks in read(); prints the
 *        result ("read -1 ENETDOWN"), then the result of a write
 *   client api IFACE                            API edge cases, one "name value" line each
 *   client recv IFACE N                         prints N frames with error-frame mask all
 *   client vec IFACE                            own frames (CAN_RAW_RECV_OWN_MSGS) through writev/readv,
 *        then (on a dup of the socket, the original closed) sendmmsg/recvmmsg of two; prints "readv ID SIZE", "sendmmsg N", "recvmmsg ID FLAGS"
 *   client busoff IFACE                         error mask all; prints "ready", then for each of two
 *        error frames: "error ID" and the result of a write right after it ("write OK|ENOBUFS")
 *   client epoll IFACE                          prints "ready", waits in epoll_wait for one
 *        frame, reads it; prints "epoll frame ID SIZE stamp RC NS" (SIOCGSTAMPNS after it)
 */
#define _GNU_SOURCE
#include <errno.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <sys/uio.h>
#include <time.h>
#include <unistd.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <linux/sockios.h>

static const char *ename(int e)
{
    switch (e) {
    case 0: return "OK";
    case ENODEV: return "ENODEV";
    case ENETDOWN: return "ENETDOWN";
    case EPIPE: return "EPIPE";
    case ENOBUFS: return "ENOBUFS";
    case EINVAL: return "EINVAL";
    case ENXIO: return "ENXIO";
    case EOPNOTSUPP: return "EOPNOTSUPP";
    case ENOENT: return "ENOENT";
    case ENOPROTOOPT: return "ENOPROTOOPT";
    case EAGAIN: return "EAGAIN";
    default: return strerror(e);
    }
}

static int64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int open_can(const char *ifname)
{
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (s < 0) {
        perror("socket");
        exit(2);
    }
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    snprintf(ifr.ifr_name, IFNAMSIZ, "%s", ifname);
    if (ioctl(s, SIOCGIFINDEX, &ifr) < 0) {
        perror("SIOCGIFINDEX");
        exit(2);
    }
    struct sockaddr_can addr = { .can_family = AF_CAN, .can_ifindex = ifr.ifr_ifindex };
    if (bind(s, (struct sockaddr *)&addr, sizeof addr) < 0) {
        perror("bind");
        exit(2);
    }
    return s;
}

static int send_commands(int s, int nmotors)
{
    for (int m = 1; m <= nmotors; m++) {
        /* MIT command: p = 0, v = 0, kp = 0, kd = 0, torque = 0 (mid-scale values) */
        struct can_frame c = { .can_id = (canid_t)m, .len = 8,
                               .data = { 0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00 } };
        while (write(s, &c, sizeof c) < 0) {
            if (errno != ENOBUFS) {
                perror("write");
                return -1;
            }
            struct timespec ms = { 0, 100000 };
            nanosleep(&ms, NULL);   /* transmit queue full: try again shortly */
        }
    }
    return nmotors;
}

/* one reply, waiting at most until deadline (CLOCK_MONOTONIC ns); 0 when none came */
static int read_reply(int s, int64_t deadline, int cycle)
{
    for (;;) {
        int64_t left = deadline - mono_ns();
        struct pollfd p = { s, POLLIN, 0 };
        int r = poll(&p, 1, left <= 0 ? 0 : (int)(left / 1000000) + 1);
        if (r <= 0)
            return 0;
        struct can_frame fr;
        char ctl[CMSG_SPACE(sizeof(struct timespec))];
        struct iovec iov = { &fr, sizeof fr };
        struct msghdr msg = { .msg_iov = &iov, .msg_iovlen = 1, .msg_control = ctl,
                              .msg_controllen = sizeof ctl };
        ssize_t n = recvmsg(s, &msg, MSG_DONTWAIT);
        int64_t now = mono_ns();
        if (n < 0 && errno == EAGAIN)
            continue;
        if (n != sizeof fr) {
            perror("recvmsg");
            exit(1);
        }
        int64_t tsn = -1;
        for (struct cmsghdr *c = CMSG_FIRSTHDR(&msg); c; c = CMSG_NXTHDR(&msg, c))
            if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SO_TIMESTAMPNS) {
                struct timespec t;
                memcpy(&t, CMSG_DATA(c), sizeof t);
                tsn = (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
            }
        printf("reply %d %d %lld %lld\n", cycle, fr.data[0], (long long)tsn, (long long)now);
        return 1;
    }
}

static int mit(const char *ifname, int cycles, int period_us, int nmotors)
{
    int s = open_can(ifname);
    int on = 1;
    if (setsockopt(s, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on) < 0) {
        perror("SO_TIMESTAMPNS");
        return 2;
    }
    struct can_filter f = { 0x000, CAN_SFF_MASK };   /* replies come on ID 0 */
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, &f, sizeof f);
    /* warm-up round (not reported): each node's first command integrates its plant's idle time */
    if (send_commands(s, nmotors) < 0)
        return 1;
    struct can_frame junk;
    for (int got = 0; got < nmotors;) {
        struct pollfd p = { s, POLLIN, 0 };
        if (poll(&p, 1, 5000) <= 0) {
            fprintf(stderr, "no reply to the warm-up round\n");
            return 1;
        }
        if (read(s, &junk, sizeof junk) == sizeof junk)
            got++;
    }
    int64_t period = (int64_t)period_us * 1000, t0 = mono_ns() + period, sent = 0, replies = 0;
    for (int k = 0; k < cycles; k++) {
        int64_t start = t0 + k * period;
        struct timespec ts = { start / 1000000000LL, start % 1000000000LL };
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        printf("cycle %d %lld\n", k, (long long)start);
        if (send_commands(s, nmotors) < 0)
            return 1;
        sent += nmotors;
        /* everything that comes until the next period (a backlog after a stall drains too) */
        while (read_reply(s, start + period, k))
            replies++;
    }
    /* the rest: until every reply is in, or 1 s without one */
    while (replies < sent && read_reply(s, mono_ns() + 1000000000LL, cycles))
        replies++;
    printf("sent %lld\nreplies %lld\n", (long long)sent, (long long)replies);
    close(s);
    return 0;
}

static int burst(const char *ifname, int n, const char *how)
{
    int s = open_can(ifname);
    int accepted = 0, enobufs = 0;
    for (int i = 0; i < n; i++) {
        struct can_frame c = { .can_id = 0x321, .len = 8, .data = { (uint8_t)i, 1, 2, 3, 4, 5, 6, 7 } };
        if (write(s, &c, sizeof c) == sizeof c)
            accepted++;
        else if (errno == ENOBUFS)
            enobufs++;
        else {
            perror("write");
            return 1;
        }
    }
    printf("accepted %d enobufs %d\n", accepted, enobufs);
    fflush(stdout);
    if (!strcmp(how, "kill"))
        raise(SIGKILL);
    close(s);
    return 0;
}

static int block(const char *ifname)
{
    int s = open_can(ifname);
    printf("ready\n");
    fflush(stdout);
    struct can_frame f;
    ssize_t n = read(s, &f, sizeof f);
    printf("read %zd %s\n", n, n < 0 ? ename(errno) : "frame");
    struct can_frame c = { .can_id = 0x55, .len = 1, .data = { 1 } };
    n = write(s, &c, sizeof c);
    printf("write %zd %s\n", n, n < 0 ? ename(errno) : "OK");
    struct pollfd p = { s, POLLIN, 0 };
    int r = poll(&p, 1, 0);
    printf("poll %d%s%s\n", r, (p.revents & POLLIN) ? " POLLIN" : "", (p.revents & POLLHUP) ? " POLLHUP" : "");
    return 0;
}

#define SHOW(name, expr) do { errno = 0; long r_ = (long)(expr); printf("%s %ld %s\n", name, r_, ename(errno)); } while (0)

static int api(const char *ifname)
{
    SHOW("if_nametoindex_bad", if_nametoindex("nosuchcan9"));
    unsigned idx = if_nametoindex(ifname);
    char nm[IF_NAMESIZE] = "";
    printf("indextoname_roundtrip %d\n", if_indextoname(idx, nm) && !strcmp(nm, ifname));
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    ifr.ifr_ifindex = (int)idx;
    SHOW("siocgifname", ioctl(s, SIOCGIFNAME, &ifr));
    printf("siocgifname_name %s\n", ifr.ifr_name);
    memset(&ifr, 0, sizeof ifr);
    snprintf(ifr.ifr_name, IFNAMSIZ, "%s", ifname);
    ioctl(s, SIOCGIFINDEX, &ifr);
    printf("siocgifindex_matches %d\n", ifr.ifr_ifindex == (int)idx);
    snprintf(ifr.ifr_name, IFNAMSIZ, "nosuchcan9");
    SHOW("siocgifindex_bad", ioctl(s, SIOCGIFINDEX, &ifr));
    int v = 0;
    socklen_t l = sizeof v;
    getsockopt(s, SOL_SOCKET, SO_DOMAIN, &v, &l);
    printf("so_domain_is_af_can %d\n", v == AF_CAN);
    struct can_frame c = { .can_id = 0x10, .len = 1 };
    SHOW("write_unbound", write(s, &c, sizeof c));
    struct sockaddr_can bad = { .can_family = AF_CAN, .can_ifindex = 987654 };
    SHOW("bind_bad_ifindex", bind(s, (struct sockaddr *)&bad, sizeof bad));
    int on = 1;
    SHOW("fd_frames_on", setsockopt(s, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on));
    int off = 0;
    SHOW("fd_frames_off", setsockopt(s, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &off, sizeof off));
    struct can_filter fl[2] = { { 0x123, 0x7FF }, { 0x200 | CAN_INV_FILTER, 0x700 } }, back[4];
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, fl, sizeof fl);
    l = sizeof back;
    getsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, back, &l);
    printf("filter_roundtrip %d\n", l == sizeof fl && !memcmp(fl, back, sizeof fl));
    struct sockaddr_can a = { .can_family = AF_CAN, .can_ifindex = (int)idx };
    SHOW("bind", bind(s, (struct sockaddr *)&a, sizeof a));
    struct timeval tv;
    SHOW("siocgstamp_none", ioctl(s, SIOCGSTAMP, &tv));
    SHOW("write_wrong_size", write(s, &c, 8));
    struct can_frame e = { .can_id = 0x10 | CAN_ERR_FLAG, .len = 1 };
    SHOW("write_error_frame", write(s, &e, sizeof e));
    struct can_frame big = { .can_id = 0x10, .len = 9 };
    SHOW("write_len9", write(s, &big, sizeof big));
    struct can_frame sff = { .can_id = 0x800, .len = 0 };
    SHOW("write_sff_id_too_big", write(s, &sff, sizeof sff));
    struct sockaddr_can got;
    l = sizeof got;
    getsockname(s, (struct sockaddr *)&got, &l);
    printf("getsockname_ifindex_matches %d\n", got.can_ifindex == (int)idx && got.can_family == AF_CAN);
    SHOW("close", close(s));
    return 0;
}

static int recv_frames(const char *ifname, int n)
{
    int s = open_can(ifname);
    can_err_mask_t m = CAN_ERR_MASK;
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &m, sizeof m);
    printf("ready\n");
    fflush(stdout);
    for (int i = 0; i < n; i++) {
        struct can_frame f;
        if (read(s, &f, sizeof f) != sizeof f) {
            perror("read");
            return 1;
        }
        struct timeval tv;
        ioctl(s, SIOCGSTAMP, &tv);
        printf("frame %08X %d %02X%02X%02X%02X\n", f.can_id, f.len, f.data[0], f.data[1], f.data[2], f.data[3]);
        fflush(stdout);
    }
    return 0;
}

static int epoll_one(const char *ifname)
{
    int s = open_can(ifname);
    int ep = epoll_create1(0);
    struct epoll_event ev = { .events = EPOLLIN, .data.fd = s };
    if (ep < 0 || epoll_ctl(ep, EPOLL_CTL_ADD, s, &ev) < 0) {
        perror("epoll");
        return 1;
    }
    printf("ready\n");
    struct epoll_event got;
    int n = epoll_wait(ep, &got, 1, 60000);
    if (n != 1) {
        printf("epoll_wait %d\n", n);
        return 1;
    }
    struct can_frame f;
    ssize_t r = read(s, &f, sizeof f);
    struct timespec ts = { 0, 0 };
    int rc = ioctl(s, SIOCGSTAMPNS, &ts);
    printf("epoll frame %03X %zd stamp %d %lld\n", f.can_id, r, rc,
           (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec);
    return 0;
}

static int vec(const char *ifname)
{
    int s = open_can(ifname);
    int on = 1;
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_RECV_OWN_MSGS, &on, sizeof on);
    struct can_frame a = { .can_id = 0x111, .len = 2, .data = { 0xAB, 0xCD } }, back;
    struct iovec head = { &a, 8 }, body = { (char *)&a + 8, 8 };
    struct iovec two[2] = { head, body };
    if (writev(s, two, 2) != sizeof a) {
        perror("writev");
        return 1;
    }
    struct iovec in[2] = { { &back, 4 }, { (char *)&back + 4, 12 } };
    ssize_t n = readv(s, in, 2);
    printf("readv %03X %zd %02X%02X\n", back.can_id, n, back.data[0], back.data[1]);
    int d = dup(s);   /* the socket lives on in its copy */
    close(s);
    s = d;
    struct can_frame f[2] = { { .can_id = 0x112, .len = 1, .data = { 1 } },
                              { .can_id = 0x113, .len = 1, .data = { 2 } } };
    struct iovec io[2] = { { &f[0], sizeof f[0] }, { &f[1], sizeof f[1] } };
    struct mmsghdr mm[2];
    memset(mm, 0, sizeof mm);
    for (int i = 0; i < 2; i++) {
        mm[i].msg_hdr.msg_iov = &io[i];
        mm[i].msg_hdr.msg_iovlen = 1;
    }
    printf("sendmmsg %d\n", sendmmsg(s, mm, 2, 0));
    struct can_frame r[2];
    struct iovec rio[2] = { { &r[0], sizeof r[0] }, { &r[1], sizeof r[1] } };
    for (int got = 0; got < 2;) {
        struct mmsghdr rm[2];
        memset(rm, 0, sizeof rm);
        for (int i = 0; i < 2 - got; i++) {
            rm[i].msg_hdr.msg_iov = &rio[got + i];
            rm[i].msg_hdr.msg_iovlen = 1;
        }
        int k = recvmmsg(s, rm, 2 - got, MSG_WAITFORONE, NULL);
        if (k <= 0) {
            perror("recvmmsg");
            return 1;
        }
        for (int i = 0; i < k; i++)
            printf("recvmmsg %03X %s\n", r[got + i].can_id,
                   (rm[i].msg_hdr.msg_flags & MSG_CONFIRM) ? "own" : "other");
        got += k;
    }
    close(s);
    return 0;
}

static int busoff(const char *ifname)
{
    int s = open_can(ifname);
    can_err_mask_t m = CAN_ERR_MASK;
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &m, sizeof m);
    printf("ready\n");
    for (int i = 0; i < 2;) {
        struct can_frame f;
        if (read(s, &f, sizeof f) != sizeof f) {
            perror("read");
            return 1;
        }
        if (!(f.can_id & CAN_ERR_FLAG))
            continue;
        struct can_frame c = { .can_id = 0x0B0 + i, .len = 1, .data = { 1 } };
        ssize_t n = write(s, &c, sizeof c);
        printf("error %08X\nwrite %s\n", f.can_id, n == sizeof c ? "OK" : ename(errno));
        i++;
    }
    close(s);
    return 0;
}

int main(int argc, char **argv)
{
    setvbuf(stdout, NULL, _IOLBF, 0);
    if (argc >= 6 && !strcmp(argv[1], "mit"))
        return mit(argv[2], atoi(argv[3]), atoi(argv[4]), atoi(argv[5]));
    if (argc >= 5 && !strcmp(argv[1], "burst"))
        return burst(argv[2], atoi(argv[3]), argv[4]);
    if (argc >= 3 && !strcmp(argv[1], "block"))
        return block(argv[2]);
    if (argc >= 3 && !strcmp(argv[1], "api"))
        return api(argv[2]);
    if (argc >= 3 && !strcmp(argv[1], "busoff"))
        return busoff(argv[2]);
    if (argc >= 3 && !strcmp(argv[1], "vec"))
        return vec(argv[2]);
    if (argc >= 3 && !strcmp(argv[1], "epoll"))
        return epoll_one(argv[2]);
    if (argc >= 4 && !strcmp(argv[1], "recv"))
        return recv_frames(argv[2], atoi(argv[3]));
    fprintf(stderr, "usage: see the comment at the top of %s\n", __FILE__);
    return 2;
}
