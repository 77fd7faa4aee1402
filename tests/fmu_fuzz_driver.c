/*
 * Fuzz driver: random FMI call sequences against an FMU's shipped sources, compiled together
 * with this file under AddressSanitizer and UndefinedBehaviorSanitizer
 * (-fsanitize=address,undefined -fno-sanitize-recover=all, tests/test_fmu_fuzz.py), so that any
 * invalid memory access, leak, overflow or other undefined behaviour aborts the run with a
 * report. One binary per FMI version (-DFUZZ_FMI=2 or 3), calling the FMI functions directly.
 *
 *   fmu_fuzz_driver TOKEN VARS_FILE SUBSTEP_VR SEED NSEQ [TRACE_SEQ]
 *
 * VARS_FILE: one line per variable, "vr type start min max" (type R = Real/Float64,
 * B = Boolean; start/min/max as numbers, nan/inf/-inf allowed), from the modelDescription.
 * Sequence i (0 <= i < NSEQ) draws every choice from its own generator seeded with SEED + i,
 * so any sequence can be replayed alone: TRACE_SEQ = i runs only sequence SEED + i and prints
 * each call and its status.
 *
 * A sequence is 1..60 calls drawn from: instantiate (right or wrong token, NULL arguments),
 * free, reset, setup/enter/exit initialisation, terminate, get/set of random value references
 * (unknown ones included) with random values (plausible, boundary, out of range, NaN, +-Inf,
 * huge, subnormal, random bit patterns), Boolean/Integer/String and the refused interfaces,
 * doStep with good and bad communication points and step sizes, FMU state get/set/free,
 * serialize/deserialize with corrupted bytes (bit flips, truncation, random bytes), logging
 * categories, and every call also with a NULL instance. Wrong call order is the rule, not the
 * exception. At the end of each sequence every live state and instance is freed (so
 * LeakSanitizer sees any leak).
 *
 * Checks besides the sanitizers (a failure is printed and counted): every status is one of the
 * standard's; instantiation with the right token and valid arguments succeeds; an unmodified
 * serialized state deserializes. Output: "sequences N calls C violations V digest D" (D: a
 * hash of every status and value returned, equal for equal seeds) and how deep the sequences
 * got (initialisations, steps, restored states). Exit 0 when V = 0. With FUZZ_CANARY set in the
 * environment the driver first reads one byte past a heap block: a sanitized build must abort
 * with an AddressSanitizer report (the test's check that the sanitizers are on).
 */
#define _POSIX_C_SOURCE 200809L
#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if FUZZ_FMI == 2
#include "fmi2Functions.h"
#elif FUZZ_FMI == 3
#include "fmi3Functions.h"
#else
#error "compile with -DFUZZ_FMI=2 or -DFUZZ_FMI=3"
#endif

/* ---- random numbers: splitmix64, one stream per sequence ------------------------------------ */

static uint64_t rngState;

static uint64_t next64(void) {
    uint64_t z = (rngState += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static unsigned below(unsigned n) { return n ? (unsigned)(next64() % n) : 0; }
static double uniform(void) { return (double)(next64() >> 11) * 0x1.0p-53; }
static int chance(double p) { return uniform() < p; }

/* ---- the model's variables ----------------------------------------------------------------- */

typedef struct { char type; double start, min, max; } Var;
static Var *vars;
static unsigned nVars;          /* value references 0..nVars-1 (a missing line: Real, no range) */
static unsigned substepVr;

static double plausible(const Var *v) {
    const double s = isfinite(v->start) ? v->start : 0.0;
    switch (below(4)) {
        case 0: return s;
        case 1: return s * (1.0 + 0.1 * (uniform() - 0.5));
        case 2: return s + (uniform() - 0.5) * 0.2;
        default:
            if (isfinite(v->min) && isfinite(v->max)) return v->min + uniform() * (v->max - v->min);
            return s + (uniform() - 0.5) * pow(10.0, 6.0 * uniform() - 3.0);
    }
}

static double randomValue(unsigned vr) {
    static const Var none = {'R', 0.0, -INFINITY, INFINITY};
    const Var *v = vr < nVars ? &vars[vr] : &none;
    const unsigned kind = below(100);
    if (kind < 45) return plausible(v);
    if (kind < 55) {                                  /* at and just beyond the range's ends */
        const double end = chance(0.5) ? v->min : v->max;
        if (!isfinite(end)) return plausible(v);
        return chance(0.5) ? end : nextafter(end, end == v->min ? -INFINITY : INFINITY);
    }
    if (kind < 65) {                                  /* clearly out of range */
        if (isfinite(v->max) && chance(0.5)) return v->max * 2.0 + 1.0;
        if (isfinite(v->min)) return v->min - 1.0 - fabs(v->min);
        return -1e9;
    }
    if (kind < 75) {
        const double special[] = {NAN, INFINITY, -INFINITY, -NAN};
        return special[below(4)];
    }
    if (kind < 88) {
        const double odd[] = {1e300, -1e300, DBL_MAX, -DBL_MAX, 5e-324, -5e-324, -0.0, 0.0,
                              DBL_MIN, 1e-300, 1e10, -1e10};
        return odd[below(12)];
    }
    uint64_t bits = next64();                         /* any bit pattern */
    double d;
    memcpy(&d, &bits, sizeof d);
    return d;
}

static unsigned randomVr(void) {
    if (chance(0.03)) return nVars + below(1000);     /* unknown */
    if (chance(0.01)) return 0xFFFFFFFFu;
    return below(nVars);
}

/* ---- bookkeeping ---------------------------------------------------------------------------- */

static unsigned long long calls = 0, violations = 0;
static uint64_t digest = 1469598103934665603ull;     /* FNV-1a over statuses and values */
static int trace = 0;
static unsigned long long seqSeed;

static void mix(const void *p, size_t n) {
    const unsigned char *b = p;
    for (size_t i = 0; i < n; i++) digest = (digest ^ b[i]) * 1099511628211ull;
}

static void violation(const char *what) {
    violations++;
    fprintf(stderr, "violation in sequence seed %llu: %s\n", seqSeed, what);
}

static int status(const char *fn, int st) {
    calls++;
    mix(&st, sizeof st);
    if (trace) printf("  %s -> %d\n", fn, st);
    if (st < 0 || st > 4) violation(fn);
    return st;
}

static unsigned long messages = 0;
/* how deep the sequences got: successful initialisations, steps, restored serialized states */
static unsigned long long initOk = 0, stepsOk = 0, stepsFailed = 0, deserOk = 0, deserRefused = 0;

#if FUZZ_FMI == 2
typedef fmi2Component Inst;
typedef fmi2FMUstate State;
#else
typedef fmi3Instance Inst;
typedef fmi3FMUState State;
#endif

#define MAX_INST 3
#define MAX_STATES 6
/* phase: what the driver believes the instance's state is (0 instantiated, 1 initialisation
 * mode, 2 step mode, 3 terminated or failed); it only biases the choice of the next call. */
typedef struct { Inst inst; double t; int phase; } Slot;
static Slot slots[MAX_INST];
static struct { State s; int owner; } states[MAX_STATES];

/* A state slot owned by instance slot `owner` (any live one if owner < 0), from a random start;
 * a random index when there is none. */
static int pickState(int owner) {
    const int start = (int)below(MAX_STATES);
    for (int i = 0; i < MAX_STATES; i++) {
        const int k = (start + i) % MAX_STATES;
        if (states[k].s && (owner < 0 || states[k].owner == owner)) return k;
    }
    return start;
}

static int pickInstance(void) {   /* a live slot, or -1 */
    int live[MAX_INST], n = 0;
    for (int i = 0; i < MAX_INST; i++)
        if (slots[i].inst) live[n++] = i;
    return n ? live[below((unsigned)n)] : -1;
}

/* ---- logging callbacks: format the message as an importer would ---------------------------- */

#if FUZZ_FMI == 2
static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status st,
                   fmi2String category, fmi2String message, ...) {
    (void)env; (void)name; (void)st; (void)category;
    char buf[4096];
    va_list ap;
    va_start(ap, message);
    vsnprintf(buf, sizeof buf, message, ap);   /* the FMU escapes '%' in its text */
    va_end(ap);
    messages++;
}
static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};
#else
static void logger(fmi3InstanceEnvironment env, fmi3Status st, fmi3String category,
                   fmi3String message) {
    (void)env; (void)st;
    volatile size_t n = strlen(category) + strlen(message);   /* both must be strings */
    (void)n;
    messages++;
}
#endif

/* ---- the calls ------------------------------------------------------------------------------ */

static const char *const categoryPool[] = {"logEvents", "logStatusWarning", "logStatusError",
                                           "nonsense", "", NULL};

static void freeStatesOf(int slot) {
    for (int k = 0; k < MAX_STATES; k++) {
        if (!states[k].s || states[k].owner != slot) continue;
#if FUZZ_FMI == 2
        status("fmi2FreeFMUstate", fmi2FreeFMUstate(slots[slot].inst, &states[k].s));
#else
        status("fmi3FreeFMUState", fmi3FreeFMUState(slots[slot].inst, &states[k].s));
#endif
        if (states[k].s) violation("FreeFMUState left the state pointer set");
        states[k].s = NULL;
    }
}

static void freeSlot(int slot) {
    freeStatesOf(slot);
#if FUZZ_FMI == 2
    fmi2FreeInstance(slots[slot].inst);
#else
    fmi3FreeInstance(slots[slot].inst);
#endif
    calls++;
    slots[slot].inst = NULL;
}

static void instantiate(const char *token) {
    int slot = -1;
    for (int i = 0; i < MAX_INST; i++)
        if (!slots[i].inst) { slot = i; break; }
    if (slot < 0) return;
    const unsigned how = below(10);     /* 0..6 valid, 7 wrong token, 8 NULL token, 9 odd args */
    const char *tok = how == 7 ? "{00000000-0000-0000-0000-000000000000}" : how == 8 ? NULL : token;
    const char *name = how == 9 ? NULL : "fuzz";
    const int logging = (int)below(2);
#if FUZZ_FMI == 2
    const fmi2Type type = how == 9 && chance(0.5) ? fmi2ModelExchange : fmi2CoSimulation;
    Inst c = fmi2Instantiate(name, type, tok, how == 9 ? NULL : "file:///tmp",
                             how == 9 && chance(0.5) ? NULL : &callbacks, fmi2False, logging);
    const int valid = how <= 6 || (how == 9 && type == fmi2CoSimulation);
#else
    const int early = (int)below(2);
    const int eventMode = how == 9 && chance(0.5);          /* refused: hasEventMode = false */
    Inst c = fmi3InstantiateCoSimulation(name, tok, NULL, fmi3False, logging, eventMode,
                                         early, NULL, 0, NULL,
                                         how == 9 && chance(0.5) ? NULL : logger, NULL);
    const int valid = how <= 6 || (how == 9 && !eventMode);
#endif
    calls++;
    const int got = c != NULL;
    mix(&got, sizeof got);
    if (trace) printf("  instantiate(how %u) -> %s\n", how, c ? "instance" : "NULL");
    if (valid && !c) violation("instantiation with the right token and valid arguments failed");
    if (!valid && c) violation("instantiation with a wrong token succeeded");
    if (c) {
        slots[slot].inst = c;
        slots[slot].t = 0;
        slots[slot].phase = 0;
    }
}

static double stepSize(Inst c) {
    const unsigned kind = below(100);
    double h;
    if (kind < 50) h = 1e-3;
    else if (kind < 65) h = 1e-3 * (1 + below(20));
    else if (kind < 75) h = uniform() * 0.05;
    else {
        const double odd[] = {0.0, -1e-3, NAN, INFINITY, -INFINITY, 1e300, 5e-324, 1e-300,
                              1e-15, 1e7};
        h = odd[below(10)];
    }
    /* keep a valid step to at most 200 sub-steps (a sub-step of 1e-9 s is legal, 1e7 of them
     * per call too, but slow under the sanitizers); absurd ones (> 1e7) stay, they are refused */
    double sub = 5e-4;
#if FUZZ_FMI == 2
    fmi2GetReal(c, &substepVr, 1, &sub);
#else
    fmi3GetFloat64(c, &substepVr, 1, &sub, 1);
#endif
    if (isfinite(h) && h > 0 && isfinite(sub) && sub > 0 && h / sub > 200 && h / sub <= 2e7)
        h = 200 * sub;
    return h;
}

static void corrupt(unsigned char *buf, size_t *size) {
    switch (below(6)) {
        case 0: break;                                                      /* intact */
        case 1: buf[below((unsigned)*size)] ^= (unsigned char)(1u << below(8)); break;  /* bit */
        case 2: *size = below((unsigned)*size); break;                      /* truncated */
        case 3: for (int k = 0; k < 8; k++) buf[below((unsigned)*size)] = (unsigned char)next64(); break;
        case 4: buf[below(96 < *size ? 96 : (unsigned)*size)] ^= 0xFF; break;    /* header */
        default: {                                                          /* in the data */
            size_t off = *size > 200 ? 100 + below((unsigned)(*size - 200)) : 0;
            buf[off] ^= 0x40;
        }
    }
}

/* The call a well-behaved importer would make next in this phase (case numbers of callOnce):
 * 60 % of the calls, so that sequences get deep (initialised, stepping, saving and restoring
 * states) while the other 40 % keep the order wrong. */
static unsigned naturalOp(int phase) {
    const double r = uniform();
    switch (phase) {
        case 0: return FUZZ_FMI == 2 && r < 0.3 ? 3u : r < 0.45 ? 8u : 4u;
        case 1: return r < 0.3 ? 8u : 5u;
        case 2:
            return r < 0.55 ? 13u : r < 0.7 ? 8u : r < 0.78 ? 10u : r < 0.85 ? 16u
                 : r < 0.9 ? 17u : r < 0.97 ? 19u : 7u;
        default: return r < 0.4 ? 2u : r < 0.8 ? 17u : 1u;
    }
}

static void callOnce(const char *token) {
    const int slot = pickInstance();
    if (slot < 0 || chance(0.02)) {
        if (slot < 0 || chance(0.5)) { instantiate(token); return; }
    }
    /* a NULL instance now and then: every function must refuse it */
    Inst c = chance(0.03) || slot < 0 ? NULL : slots[slot].inst;
    const unsigned op = slot >= 0 && chance(0.6) ? naturalOp(slots[slot].phase) : below(23);
    Slot *const sl = c ? &slots[slot] : NULL;
    unsigned vr[8];
    double val[8];
    const size_t n = below(9);
    for (size_t i = 0; i < n; i++) {
        vr[i] = randomVr();
        val[i] = randomValue(vr[i]);
    }
    const int nullArrays = chance(0.05);
#if FUZZ_FMI == 2
    fmi2Boolean flags[8];
    for (size_t i = 0; i < n; i++) flags[i] = chance(0.1) ? (fmi2Boolean)next64() : (fmi2Boolean)below(2);
    switch (op) {
        case 0: instantiate(token); break;
        case 1: if (c && chance(0.3)) freeSlot(slot); break;
        case 2:
            if (status("fmi2Reset", fmi2Reset(c)) == fmi2OK && sl) { sl->t = 0; sl->phase = 0; }
            break;
        case 3: {
            const double t0 = chance(0.8) ? 0.0 : randomValue(0);
            const int stopDef = (int)below(2);
            const double stop = chance(0.7) ? t0 + 10 * uniform() : randomValue(0);
            status("fmi2SetupExperiment", fmi2SetupExperiment(c, (int)below(2), uniform(), t0, stopDef, stop));
            if (c) slots[slot].t = t0;
            break;
        }
        case 4:
            if (status("fmi2EnterInitializationMode", fmi2EnterInitializationMode(c)) == fmi2OK && sl) sl->phase = 1;
            break;
        case 5: case 6:
            if (status("fmi2ExitInitializationMode", fmi2ExitInitializationMode(c)) <= fmi2Warning && sl) {
                initOk++;
                sl->phase = 2;
            }
            break;
        case 7:
            if (status("fmi2Terminate", fmi2Terminate(c)) == fmi2OK && sl) sl->phase = 3;
            break;
        case 8: case 9:
            status("fmi2SetReal", fmi2SetReal(c, nullArrays ? NULL : vr, n, nullArrays ? NULL : val));
            break;
        case 10: {
            double out[8];
            if (status("fmi2GetReal", fmi2GetReal(c, nullArrays ? NULL : vr, n, nullArrays ? NULL : out)) <= fmi2Warning)
                mix(out, n * sizeof(double));
            break;
        }
        case 11:
            if (chance(0.5)) status("fmi2SetBoolean", fmi2SetBoolean(c, nullArrays ? NULL : vr, n, flags));
            else if (status("fmi2GetBoolean", fmi2GetBoolean(c, vr, n, flags)) <= fmi2Warning)
                mix(flags, n * sizeof(fmi2Boolean));
            break;
        case 12: {
            fmi2Integer ints[8] = {0};
            fmi2String strs[8] = {0};
            switch (below(4)) {
                case 0: status("fmi2GetInteger", fmi2GetInteger(c, vr, n, ints)); break;
                case 1: status("fmi2SetInteger", fmi2SetInteger(c, vr, n, ints)); break;
                case 2: status("fmi2GetString", fmi2GetString(c, vr, n, strs)); break;
                default: status("fmi2SetString", fmi2SetString(c, vr, n, strs)); break;
            }
            break;
        }
        case 13: case 14: case 15: {
            double t = slots[slot < 0 ? 0 : slot].t;
            if (c && chance(0.6)) {
                const fmi2ValueReference timeVr = 0;
                fmi2GetReal(c, &timeVr, 1, &t);
            }
            if (chance(0.05)) t += chance(0.5) ? 1.0 : -1e-3;
            const double h = c ? stepSize(c) : 1e-3;
            const int st = status("fmi2DoStep", fmi2DoStep(c, t, h, (int)below(2)));
            if (st == fmi2OK && c) {
                slots[slot].t = t + h;
                stepsOk++;
            } else {
                stepsFailed++;
                if (st == fmi2Error && sl && sl->phase == 2 && chance(0.5)) sl->phase = 3;
            }
            break;
        }
        case 16: {
            int k = (int)below(MAX_STATES);
            if (states[k].s && states[k].owner != slot) break;   /* another instance's */
            if (status("fmi2GetFMUstate", fmi2GetFMUstate(c, &states[k].s)) == fmi2OK && c)
                states[k].owner = slot;
            break;
        }
        case 17: {
            int k = chance(0.8) ? pickState(-1) : (int)below(MAX_STATES);
            if (!c || !states[k].s) { status("fmi2SetFMUstate", fmi2SetFMUstate(c, NULL)); break; }
            if (status("fmi2SetFMUstate", fmi2SetFMUstate(c, states[k].s)) == fmi2OK) sl->phase = 2;
            break;
        }
        case 18: {
            int k = (int)below(MAX_STATES);
            if (states[k].s && states[k].owner == slot && c) {
                status("fmi2FreeFMUstate", fmi2FreeFMUstate(c, &states[k].s));
                states[k].s = NULL;
            } else {
                fmi2FMUstate none = NULL;
                status("fmi2FreeFMUstate", fmi2FreeFMUstate(c, &none));
            }
            break;
        }
        case 19: {
            int k = pickState(slot);
            if (!c || !states[k].s || states[k].owner != slot) break;
            size_t size = 0;
            if (status("fmi2SerializedFMUstateSize", fmi2SerializedFMUstateSize(c, states[k].s, &size)) != fmi2OK)
                break;
            unsigned char *buf = malloc(size ? size : 1);
            if (status("fmi2SerializeFMUstate", fmi2SerializeFMUstate(c, states[k].s, (fmi2Byte *)buf, size)) != fmi2OK) {
                free(buf);
                break;
            }
            mix(buf, size);
            size_t used = size;
            unsigned char *copy = malloc(size ? size : 1);
            memcpy(copy, buf, size);
            corrupt(buf, &used);
            const int intact = used == size && memcmp(copy, buf, size) == 0;
            free(copy);
            int j = (int)below(MAX_STATES);
            if (states[j].s && states[j].owner != slot) j = -1;
            fmi2FMUstate fresh = NULL;
            fmi2FMUstate *into = j >= 0 ? &states[j].s : &fresh;
            /* a buffer exactly as large as the data: ASan sees any read beyond it */
            unsigned char *exact = malloc(used ? used : 1);
            memcpy(exact, buf, used);
            const int st = status("fmi2DeSerializeFMUstate", fmi2DeSerializeFMUstate(c, (fmi2Byte *)exact, used, into));
            if (intact && st != fmi2OK) violation("an intact serialized state was refused");
            if (st == fmi2OK) deserOk++; else deserRefused++;
            if (j >= 0 && states[j].s) states[j].owner = slot;
            if (fresh) fmi2FreeFMUstate(c, &fresh);
            free(exact);
            free(buf);
            break;
        }
        case 20: {
            const char *cats[4];
            const size_t nc = below(5);
            for (size_t i = 0; i < nc; i++) cats[i] = categoryPool[below(6)];
            status("fmi2SetDebugLogging", fmi2SetDebugLogging(c, (int)below(2), nc, chance(0.1) ? NULL : cats));
            break;
        }
        case 21: {
            fmi2Status s2;
            fmi2Real r;
            fmi2Integer i2;
            fmi2Boolean b2;
            fmi2String str;
            switch (below(6)) {
                case 0: status("fmi2GetStatus", fmi2GetStatus(c, (fmi2StatusKind)below(4), &s2)); break;
                case 1: status("fmi2GetRealStatus", fmi2GetRealStatus(c, (fmi2StatusKind)below(4), &r)); break;
                case 2: status("fmi2GetIntegerStatus", fmi2GetIntegerStatus(c, (fmi2StatusKind)below(4), &i2)); break;
                case 3: status("fmi2GetBooleanStatus", fmi2GetBooleanStatus(c, (fmi2StatusKind)below(4), &b2)); break;
                case 4: status("fmi2GetStringStatus", fmi2GetStringStatus(c, (fmi2StatusKind)below(4), &str)); break;
                default: status("fmi2CancelStep", fmi2CancelStep(c)); break;
            }
            break;
        }
        default: {
            fmi2Integer order[8] = {1, 1, 1, 1, 1, 1, 1, 1};
            double out[8] = {0};
            switch (below(4)) {
                case 0: status("fmi2SetRealInputDerivatives", fmi2SetRealInputDerivatives(c, vr, n, order, val)); break;
                case 1: status("fmi2GetRealOutputDerivatives", fmi2GetRealOutputDerivatives(c, vr, n, order, out)); break;
                case 2: status("fmi2GetDirectionalDerivative", fmi2GetDirectionalDerivative(c, vr, n, vr, n, val, out)); break;
                default: status("fmi2SetTime", fmi2SetTime(c, uniform())); break;
            }
            break;
        }
    }
#else
    fmi3Boolean flags[8];
    for (size_t i = 0; i < n; i++) flags[i] = below(2) != 0;
    const size_t nValues = chance(0.05) ? n + 1 : n;
    fmi3Boolean ev = 0, term = 0, early = 0;
    fmi3Float64 last = 0;
    switch (op) {
        case 0: instantiate(token); break;
        case 1: if (c && chance(0.3)) freeSlot(slot); break;
        case 2:
            if (status("fmi3Reset", fmi3Reset(c)) == fmi3OK && sl) { sl->t = 0; sl->phase = 0; }
            break;
        case 3: case 4: {
            const double t0 = chance(0.8) ? 0.0 : randomValue(0);
            const int stopDef = (int)below(2);
            const double stop = chance(0.7) ? t0 + 10 * uniform() : randomValue(0);
            if (status("fmi3EnterInitializationMode",
                       fmi3EnterInitializationMode(c, below(2) != 0, uniform(), t0, stopDef, stop)) == fmi3OK && sl) {
                sl->t = t0;
                sl->phase = 1;
            }
            break;
        }
        case 5: case 6:
            if (status("fmi3ExitInitializationMode", fmi3ExitInitializationMode(c)) <= fmi3Warning && sl) {
                initOk++;
                sl->phase = 2;
            }
            break;
        case 7:
            if (status("fmi3Terminate", fmi3Terminate(c)) == fmi3OK && sl) sl->phase = 3;
            break;
        case 8: case 9:
            status("fmi3SetFloat64", fmi3SetFloat64(c, nullArrays ? NULL : vr, n, nullArrays ? NULL : val, nValues));
            break;
        case 10: {
            double out[9];
            if (status("fmi3GetFloat64", fmi3GetFloat64(c, nullArrays ? NULL : vr, n, nullArrays ? NULL : out, nValues)) <= fmi3Warning)
                mix(out, n * sizeof(double));
            break;
        }
        case 11:
            if (chance(0.5)) status("fmi3SetBoolean", fmi3SetBoolean(c, nullArrays ? NULL : vr, n, flags, nValues));
            else if (status("fmi3GetBoolean", fmi3GetBoolean(c, vr, n, flags, n)) <= fmi3Warning)
                mix(flags, n * sizeof(fmi3Boolean));
            break;
        case 12: {
            fmi3Int32 ints[8] = {0};
            fmi3String strs[8] = {0};
            fmi3Float32 f32[8] = {0};
            fmi3UInt64 u64[8] = {0};
            size_t sizes[8] = {0};
            fmi3Binary bins[8] = {0};
            fmi3Clock clocks[8] = {0};
            switch (below(9)) {
                case 0: status("fmi3GetInt32", fmi3GetInt32(c, vr, n, ints, n)); break;
                case 1: status("fmi3SetInt32", fmi3SetInt32(c, vr, n, ints, n)); break;
                case 2: status("fmi3GetString", fmi3GetString(c, vr, n, strs, n)); break;
                case 3: status("fmi3SetString", fmi3SetString(c, vr, n, strs, n)); break;
                case 4: status("fmi3GetFloat32", fmi3GetFloat32(c, vr, n, f32, n)); break;
                case 5: status("fmi3SetUInt64", fmi3SetUInt64(c, vr, n, u64, n)); break;
                case 6: status("fmi3GetBinary", fmi3GetBinary(c, vr, n, sizes, bins, n)); break;
                case 7: status("fmi3GetClock", fmi3GetClock(c, vr, n, clocks)); break;
                default: status("fmi3SetClock", fmi3SetClock(c, vr, n, clocks)); break;
            }
            break;
        }
        case 13: case 14: case 15: {
            double t = slots[slot < 0 ? 0 : slot].t;
            if (c && chance(0.6)) {
                const fmi3ValueReference timeVr = 0;
                fmi3GetFloat64(c, &timeVr, 1, &t, 1);
            }
            if (chance(0.05)) t += chance(0.5) ? 1.0 : -1e-3;
            const double h = c ? stepSize(c) : 1e-3;
            const int nullOut = chance(0.03);
            const int st = status("fmi3DoStep", fmi3DoStep(c, t, h, below(2) != 0, nullOut ? NULL : &ev,
                                                           &term, &early, &last));
            if (st == fmi3OK && c) {
                slots[slot].t = t + h;
                stepsOk++;
            } else {
                stepsFailed++;
                if (st == fmi3Error && sl && sl->phase == 2 && chance(0.5)) sl->phase = 3;
            }
            mix(&last, sizeof last);
            break;
        }
        case 16: {
            int k = (int)below(MAX_STATES);
            if (states[k].s && states[k].owner != slot) break;
            if (status("fmi3GetFMUState", fmi3GetFMUState(c, &states[k].s)) == fmi3OK && c)
                states[k].owner = slot;
            break;
        }
        case 17: {
            int k = chance(0.8) ? pickState(-1) : (int)below(MAX_STATES);
            if (!c || !states[k].s) { status("fmi3SetFMUState", fmi3SetFMUState(c, NULL)); break; }
            if (status("fmi3SetFMUState", fmi3SetFMUState(c, states[k].s)) == fmi3OK) sl->phase = 2;
            break;
        }
        case 18: {
            int k = (int)below(MAX_STATES);
            if (states[k].s && states[k].owner == slot && c) {
                status("fmi3FreeFMUState", fmi3FreeFMUState(c, &states[k].s));
                states[k].s = NULL;
            } else {
                fmi3FMUState none = NULL;
                status("fmi3FreeFMUState", fmi3FreeFMUState(c, &none));
            }
            break;
        }
        case 19: {
            int k = pickState(slot);
            if (!c || !states[k].s || states[k].owner != slot) break;
            size_t size = 0;
            if (status("fmi3SerializedFMUStateSize", fmi3SerializedFMUStateSize(c, states[k].s, &size)) != fmi3OK)
                break;
            unsigned char *buf = malloc(size ? size : 1);
            if (status("fmi3SerializeFMUState", fmi3SerializeFMUState(c, states[k].s, buf, size)) != fmi3OK) {
                free(buf);
                break;
            }
            mix(buf, size);
            size_t used = size;
            unsigned char *copy = malloc(size ? size : 1);
            memcpy(copy, buf, size);
            corrupt(buf, &used);
            const int intact = used == size && memcmp(copy, buf, size) == 0;
            free(copy);
            int j = (int)below(MAX_STATES);
            if (states[j].s && states[j].owner != slot) j = -1;
            fmi3FMUState fresh = NULL;
            fmi3FMUState *into = j >= 0 ? &states[j].s : &fresh;
            unsigned char *exact = malloc(used ? used : 1);
            memcpy(exact, buf, used);
            const int st = status("fmi3DeserializeFMUState", fmi3DeserializeFMUState(c, exact, used, into));
            if (intact && st != fmi3OK) violation("an intact serialized state was refused");
            if (st == fmi3OK) deserOk++; else deserRefused++;
            if (j >= 0 && states[j].s) states[j].owner = slot;
            if (fresh) fmi3FreeFMUState(c, &fresh);
            free(exact);
            free(buf);
            break;
        }
        case 20: {
            const char *cats[4];
            const size_t nc = below(5);
            for (size_t i = 0; i < nc; i++) cats[i] = categoryPool[below(6)];
            status("fmi3SetDebugLogging", fmi3SetDebugLogging(c, below(2) != 0, nc, chance(0.1) ? NULL : cats));
            break;
        }
        case 21: {
            fmi3Boolean a = 0, b = 0, d = 0, e = 0, f = 0;
            fmi3Float64 next = 0;
            size_t count = 0;
            switch (below(7)) {
                case 0: status("fmi3EnterStepMode", fmi3EnterStepMode(c)); break;
                case 1: status("fmi3EnterEventMode", fmi3EnterEventMode(c)); break;
                case 2: status("fmi3EnterConfigurationMode", fmi3EnterConfigurationMode(c)); break;
                case 3: status("fmi3ExitConfigurationMode", fmi3ExitConfigurationMode(c)); break;
                case 4: status("fmi3UpdateDiscreteStates", fmi3UpdateDiscreteStates(c, &a, &b, &d, &e, &f, &next)); break;
                case 5: status("fmi3GetNumberOfContinuousStates", fmi3GetNumberOfContinuousStates(c, &count)); break;
                default: status("fmi3EvaluateDiscreteStates", fmi3EvaluateDiscreteStates(c)); break;
            }
            break;
        }
        default: {
            fmi3Int32 order[8] = {1, 1, 1, 1, 1, 1, 1, 1};
            double out[8] = {0};
            size_t nDeps = 0;
            switch (below(4)) {
                case 0: status("fmi3GetOutputDerivatives", fmi3GetOutputDerivatives(c, vr, n, order, out, n)); break;
                case 1: status("fmi3GetDirectionalDerivative", fmi3GetDirectionalDerivative(c, vr, n, vr, n, val, n, out, n)); break;
                case 2: status("fmi3GetNumberOfVariableDependencies", fmi3GetNumberOfVariableDependencies(c, n ? vr[0] : 0, &nDeps)); break;
                default: status("fmi3SetTime", fmi3SetTime(c, uniform())); break;
            }
            break;
        }
    }
#endif
}

/* ---- main ---------------------------------------------------------------------------------- */

static void readVars(const char *path) {
    FILE *f = fopen(path, "r");
    if (!f) { perror(path); exit(2); }
    unsigned vr;
    char type;
    char s0[64], s1[64], s2[64];
    size_t cap = 0;
    while (fscanf(f, "%u %c %63s %63s %63s", &vr, &type, s0, s1, s2) == 5) {
        if (vr >= 1u << 20) { fprintf(stderr, "absurd value reference %u\n", vr); exit(2); }
        if (vr >= cap) {
            size_t old = cap;
            cap = vr + 64;
            vars = realloc(vars, cap * sizeof(Var));
            for (size_t i = old; i < cap; i++) vars[i] = (Var){'R', 0.0, -INFINITY, INFINITY};
        }
        vars[vr] = (Var){type, strtod(s0, NULL), strtod(s1, NULL), strtod(s2, NULL)};
        if (vr + 1 > nVars) nVars = vr + 1;
    }
    fclose(f);
    if (!nVars) { fprintf(stderr, "%s: no variables\n", path); exit(2); }
}

int main(int argc, char **argv) {
    if (argc < 6 || argc > 7) {
        fprintf(stderr, "usage: %s TOKEN VARS_FILE SUBSTEP_VR SEED NSEQ [TRACE_SEQ]\n", argv[0]);
        return 2;
    }
    if (getenv("FUZZ_CANARY")) {   /* proves the sanitizers are on: a heap overflow read */
        volatile char *p = malloc(8);
        volatile char c = p[8 + (argc > 100)];
        (void)c;
        free((void *)p);
    }
    const char *token = argv[1];
    readVars(argv[2]);
    substepVr = (unsigned)strtoul(argv[3], NULL, 10);
    const unsigned long long seed = strtoull(argv[4], NULL, 10);
    unsigned long long nSeq = strtoull(argv[5], NULL, 10), first = 0;
    if (argc == 7) {
        first = strtoull(argv[6], NULL, 10);
        nSeq = first + 1;
        trace = 1;
    }
    for (unsigned long long i = first; i < nSeq; i++) {
        seqSeed = seed + i;
        rngState = seqSeed;
        if (trace) printf("sequence seed %llu\n", seqSeed);
        const unsigned length = 1 + below(60);
        for (unsigned k = 0; k < length; k++) callOnce(token);
        for (int s = 0; s < MAX_INST; s++)
            if (slots[s].inst) freeSlot(s);
    }
    free(vars);
    printf("sequences %llu calls %llu violations %llu messages %lu digest %016llx\n", nSeq - first,
           calls, violations, messages, (unsigned long long)digest);
    printf("initialised %llu steps_ok %llu steps_refused %llu states_restored %llu "
           "states_refused %llu\n", initOk, stepsOk, stepsFailed, deserOk, deserRefused);
    return violations ? 1 : 0;
}
