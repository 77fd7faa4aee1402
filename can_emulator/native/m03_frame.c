/* The emulator's per-frame arithmetic in C, called through ctypes (can_emulator/native.py):
 * the exact length on the wire of a classical CAN 2.0A/2.0B frame (CRC-15 over SOF..data, bit
 * stuffing of SOF..CRC, unstuffed trailer), as can_emulator/frame_timing.py documents it.
 * This is the only implementation the package runs; tests/test_can_bus_timing.py checks it
 * against can-utils' canframelen.c vectors and a bit-serial ISO 11898-1 transmitter in Python.
 *
 * Frame bits, MSB first, before stuffing:
 *   standard: SOF(0) ID(11) RTR IDE(0) r0(0) DLC(4) data(8*n)            19 + 8n bits
 *   extended: SOF(0) base(11) SRR(1) IDE(1) ext(18) RTR r1(0) r0(0) DLC(4) data(8*n)  39 + 8n
 * then CRC-15 (poly 0x4599, init 0); stuffing: after five equal bits one opposite bit, which
 * counts towards the next run; trailer: CRC delimiter, ACK slot, ACK delimiter, EOF(7),
 * intermission(3) = 13 bits, never stuffed. A remote frame carries no data field. */
#include <stdint.h>
#include <string.h>

#define TRAILER_BITS 13
#define CAN_EFF_FLAG 0x80000000u   /* <linux/can.h>: extended frame format */
#define CAN_RTR_FLAG 0x40000000u   /* remote transmission request */
#define CAN_ERR_FLAG 0x20000000u   /* error frame */
#define MAX_HELPER_BITS 160   /* the test helpers take at most 20 bytes (a frame: <= 118 bits) */

/* The transmitter, one bit at a time: the CRC-15 shift register over the bits it is fed, and
 * the stuff bits it inserts (after five equal bits one opposite bit, which counts towards the
 * next run; a run of five that ends on the last bit still gets its stuff bit, as on the wire
 * where the CRC delimiter follows). Each frame's bits pass through once, in order. */
typedef struct {
    uint32_t crc;
    int run, last, stuffed;
} tx;

static inline void crc_bit(tx *t, int bit) {
    uint32_t next = (uint32_t)bit ^ ((t->crc >> 14) & 1);
    t->crc = (t->crc << 1) & 0x7FFF;
    if (next) t->crc ^= 0x4599;
}

static inline void stuff_bit(tx *t, int bit) {
    t->run = (bit == t->last) ? t->run + 1 : 1;
    t->last = bit;
    if (t->run == 5) {
        t->stuffed++;
        t->last = !bit;      /* the stuff bit starts the next run */
        t->run = 1;
    }
}

/* The same transmitter a byte at a time (the per-frame path: ~10x fewer steps than a bit at a
 * time), by tables that the bit-serial functions above fill: crc_table[x] is the register's
 * feedback after 8 bits with x in its top 8 bits; stuff_table[s][b] the stuff bits the 8 bits
 * of b add from stuffing state s (0: nothing sent yet; 1 + 4*last + run-1 otherwise), with the
 * state after them. A frame's bits are gathered into whole bytes first (bit_writer). */
static uint16_t crc_table[256];
static uint8_t stuff_table[9][256];     /* (stuff bits << 4) | next state */

static int stuff_state(const tx *t) { return t->last < 0 ? 0 : 1 + 4 * t->last + t->run - 1; }

/* A transmitter in stuffing state s (stuff_state's inverse; its CRC and count zero). */
static tx in_state(int s) {
    tx t = {0, s == 0 ? 0 : (s - 1) % 4 + 1, s == 0 ? -1 : (s - 1) / 4, 0};
    return t;
}

/* filled when the library is loaded (before any call can read them, in any thread) */
__attribute__((constructor)) static void fill_tables(void) {
    for (int x = 0; x < 256; x++) {
        tx t = {(uint32_t)x << 7, 0, -1, 0};
        for (int i = 0; i < 8; i++) crc_bit(&t, 0);
        crc_table[x] = (uint16_t)t.crc;
    }
    for (int s = 0; s < 9; s++) {
        for (int b = 0; b < 256; b++) {
            tx t = in_state(s);
            for (int i = 7; i >= 0; i--) stuff_bit(&t, (b >> i) & 1);
            stuff_table[s][b] = (uint8_t)((t.stuffed << 4) | stuff_state(&t));
        }
    }
}

typedef struct {
    uint8_t bytes[16];     /* a classical frame's SOF..CRC: at most 39 + 64 + 15 = 118 bits */
    int n;                 /* whole bytes written */
    uint32_t acc;          /* the bits not yet a whole byte (nacc < 8 of them, low bits) */
    int nacc;
} bit_writer;

static void write_bits(bit_writer *w, uint32_t value, int nbits) {   /* nbits <= 24 */
    w->acc = (w->acc << nbits) | (value & ((1u << nbits) - 1));
    w->nacc += nbits;
    while (w->nacc >= 8) {
        w->nacc -= 8;
        w->bytes[w->n++] = (uint8_t)(w->acc >> w->nacc);
    }
    w->acc &= (1u << w->nacc) - 1;
}

/* Exact bits of a validated frame: ident (11 or 29 bits), ext, rtr, dlc 0..8 (else -2), data
 * (dlc bytes, ignored for a remote frame). */
int m03_frame_bits(uint32_t ident, int ext, int rtr, int dlc, const uint8_t *data) {
    bit_writer w = {{0}, 0, 0, 0};
    int n;
    if (dlc < 0 || dlc > 8) return -2;
    rtr = rtr ? 1 : 0;
    if (ext) {   /* SOF(0), base ID, SRR(1), IDE(1), extension, RTR, r1(0), r0(0) */
        write_bits(&w, (ident >> 18) & 0x7FF, 12);
        write_bits(&w, 3, 2);
        write_bits(&w, ident & 0x3FFFF, 18);
        write_bits(&w, (uint32_t)rtr << 2, 3);
        n = 39;
    } else {     /* SOF(0), ID, RTR, IDE(0), r0(0) */
        write_bits(&w, ((ident & 0x7FF) << 3) | ((uint32_t)rtr << 2), 15);
        n = 19;
    }
    write_bits(&w, (uint32_t)dlc & 0xF, 4);
    if (!rtr) {
        for (int i = 0; i < dlc; i++) write_bits(&w, data[i], 8);
        n += 8 * dlc;
    }
    /* the CRC over SOF..data: the whole bytes by the table, the rest (< 8 bits) bit by bit */
    tx t = {0, 0, -1, 0};
    for (int i = 0; i < w.n; i++)
        t.crc = ((t.crc << 8) & 0x7FFF) ^ crc_table[((t.crc >> 7) ^ w.bytes[i]) & 0xFF];
    for (int i = w.nacc - 1; i >= 0; i--) crc_bit(&t, (int)((w.acc >> i) & 1));
    write_bits(&w, t.crc, 15);
    /* the stuffing of SOF..CRC the same way */
    int state = 0, stuffed = 0;
    for (int i = 0; i < w.n; i++) {
        const uint8_t e = stuff_table[state][w.bytes[i]];
        stuffed += e >> 4;
        state = e & 0xF;
    }
    tx s = in_state(state);
    for (int i = w.nacc - 1; i >= 0; i--) stuff_bit(&s, (int)((w.acc >> i) & 1));
    return n + 15 + stuffed + s.stuffed + TRAILER_BITS;
}

/* The same for a member's 16-byte Linux struct can_frame (host byte order), validated as the
 * bus validates what members send: >= 0 the frame's bits; -1 CAN_ERR_FLAG set (members may not
 * send error frames), -2 length above 8, -3 identifier out of range for its format. */
int m03_can_frame_bits(const uint8_t *frame) {
    uint32_t can_id;
    memcpy(&can_id, frame, 4);
    int len = frame[4];
    if (can_id & CAN_ERR_FLAG) return -1;
    if (len > 8) return -2;
    int ext = (can_id & CAN_EFF_FLAG) != 0;
    int rtr = (can_id & CAN_RTR_FLAG) != 0;
    uint32_t ident = can_id & 0x1FFFFFFFu;
    if (!ext && ident > 0x7FF) return -3;
    return m03_frame_bits(ident, ext, rtr, len, frame + 8);
}

/* A frame's canonical 16-byte struct can_frame (host byte order; pad and reserved bytes, data
 * past len and a remote frame's data zeroed, as can_frame.CAN_FRAME packs the bus's frames)
 * into out, and its exact bits as m03_can_frame_bits gives them (< 0: invalid). For the bus
 * model's hot paths: one C call instead of a struct pack and a length call. */
int m03_pack_can_frame(void *out, uint32_t can_id, const uint8_t *data, int len) {
    uint8_t *frame = (uint8_t *)out;
    memset(frame, 0, 16);
    memcpy(frame, &can_id, 4);
    frame[4] = (uint8_t)len;
    if (len >= 0 && len <= 8 && !(can_id & CAN_RTR_FLAG)) memcpy(frame + 8, data, (size_t)len);
    return m03_can_frame_bits(frame);
}

/* A member's 16-byte struct can_frame as the bus keeps it: its canonical 16 bytes into out, its
 * ID and length, and its bits (< 0: invalid), as m03_can_frame_bits gives them. */
int m03_canonical_frame(const uint8_t *frame, void *out, uint32_t *can_id, int *len) {
    memcpy(can_id, frame, 4);
    *len = frame[4];
    return m03_pack_can_frame(out, *can_id, frame + 8, frame[4]);
}

/* CRC-15 and stuff-bit count of the nbits least significant bits of a big-endian byte string
 * (left-padded to whole bytes), for tests and frame_timing's helpers: the same transmitter. */
static int bit_at(const uint8_t *bytes, int nbits, int i) {
    int k = ((nbits + 7) / 8) * 8 - nbits + i;
    return (bytes[k >> 3] >> (7 - (k & 7))) & 1;
}

int m03_crc15(const uint8_t *bytes, int nbits) {
    tx t = {0, 0, -1, 0};
    if (nbits < 0 || nbits > MAX_HELPER_BITS) return -1;
    for (int i = 0; i < nbits; i++) crc_bit(&t, bit_at(bytes, nbits, i));
    return (int)t.crc;
}

int m03_stuff_bits(const uint8_t *bytes, int nbits) {
    tx t = {0, 0, -1, 0};
    if (nbits < 0 || nbits > MAX_HELPER_BITS) return -1;
    for (int i = 0; i < nbits; i++) stuff_bit(&t, bit_at(bytes, nbits, i));
    return t.stuffed;
}

/* ------------------------------------------------------------------------------------------
 * The co-simulation master's per-step FMI calls (can_emulator/fmu_port.py): latching the
 * inputs is one call here (every input group gathered from the master's value vector and set),
 * a step is one call (doStep, then every output group read and scattered into the output
 * vector), instead of one ctypes call and a Python conversion per FMI function. The FMI
 * functions are the FMU's own, passed in as pointers; the calls and their order are those
 * fmu_port.py's Python path makes (FmuPort.set_inputs, step, read).
 * ------------------------------------------------------------------------------------------ */
#include <stdbool.h>
#include <stddef.h>

enum { M03_F64 = 0, M03_BOOL3 = 1, M03_I32 = 2 };

typedef struct {
    void *fn;              /* fmi3Set/GetFloat64, fmi3Set/GetBoolean, fmi3GetInt32 (or fmi2 ...) */
    const uint32_t *vr;
    size_t n;
    void *buf;             /* n values: double, bool (FMI 3 Boolean) or int32 */
    const int64_t *idx;    /* the n positions in the master's value vector */
    int kind;
} m03_group;

typedef struct {
    int fmi3;
    void *instance;
    void *do_step;
    int n_in, n_out;
    m03_group *in, *out;
    bool flags[3];         /* FMI 3 doStep: eventHandlingNeeded, terminateSimulation, earlyReturn */
    double last;           /* lastSuccessfulTime */
} m03_fmu;

typedef int (*set_get3_t)(void *, const uint32_t *, size_t, void *, size_t);
typedef int (*set_get2_t)(void *, const uint32_t *, size_t, void *);
typedef int (*do_step3_t)(void *, double, double, bool, bool *, bool *, bool *, double *);
typedef int (*do_step2_t)(void *, double, double, int);

static int call_group(const m03_fmu *f, const m03_group *g) {
    return f->fmi3 ? ((set_get3_t)g->fn)(f->instance, g->vr, g->n, g->buf, g->n)
                   : ((set_get2_t)g->fn)(f->instance, g->vr, g->n, g->buf);
}

/* Set every input group from u (float64 groups copied, FMI 3 Booleans true above 0.5; integer
 * groups are not handled here). Returns the status of the first call that is not OK/Warning
 * (its group in *failed), else 0. */
int m03_fmu_set_inputs(const m03_fmu *f, const double *u, int *failed) {
    for (int k = 0; k < f->n_in; k++) {
        const m03_group *g = &f->in[k];
        if (g->kind == M03_F64) {
            double *b = (double *)g->buf;
            for (size_t j = 0; j < g->n; j++) b[j] = u[g->idx[j]];
        } else if (g->kind == M03_BOOL3) {
            bool *b = (bool *)g->buf;
            for (size_t j = 0; j < g->n; j++) b[j] = u[g->idx[j]] > 0.5;
        } else {
            *failed = k;
            return -1;
        }
        int s = call_group(f, g);
        if (s != 0 && s != 1) { *failed = k; return s; }
    }
    return 0;
}

/* doStep from t by h, then read every output group into y. A failing doStep: *failed = -1;
 * a failing getter: its group. Returns that status, else 0. */
int m03_fmu_step_read(m03_fmu *f, double t, double h, double *y, int *failed) {
    int s = f->fmi3 ? ((do_step3_t)f->do_step)(f->instance, t, h, true, &f->flags[0], &f->flags[1],
                                               &f->flags[2], &f->last)
                    : ((do_step2_t)f->do_step)(f->instance, t, h, 1);
    if (s != 0 && s != 1) { *failed = -1; return s; }
    for (int k = 0; k < f->n_out; k++) {
        const m03_group *g = &f->out[k];
        s = call_group(f, g);
        if (s != 0 && s != 1) { *failed = k; return s; }
        if (g->kind == M03_F64) {
            const double *b = (const double *)g->buf;
            for (size_t j = 0; j < g->n; j++) y[g->idx[j]] = b[j];
        } else if (g->kind == M03_BOOL3) {
            const bool *b = (const bool *)g->buf;
            for (size_t j = 0; j < g->n; j++) y[g->idx[j]] = b[j] ? 1.0 : 0.0;
        } else {
            const int32_t *b = (const int32_t *)g->buf;
            for (size_t j = 0; j < g->n; j++) y[g->idx[j]] = (double)b[j];
        }
    }
    return 0;
}
