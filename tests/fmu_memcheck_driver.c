/*
 * Memory-check driver: loads an FMU binary (FMI 2.0 or 3.0 Co-Simulation) with dlopen and walks
 * it through a full life cycle plus the awkward corners of the API, so that a run under valgrind
 * (tests/test_fmu_memcheck.py) finds invalid reads/writes, uses of uninitialised values and leaks
 * in the glue and the generated core:
 *   instantiate, set every settable variable, initialise, step, get/set/serialise/deserialise
 *   the FMU state (fresh and reused buffers), zero-length and NULL-array get/set, bad values,
 *   a step that fails, reset and re-run (must reproduce the first run bit-exactly), terminate and
 *   read after it, free.
 *
 *   fmu_memcheck_driver 2|3 LIB TOKEN NVARS NSTEPS SUBSTEP_VR [BOOLEAN_VRS]
 *
 * NVARS: number of value references (0..NVARS-1, Real/Float64 except BOOLEAN_VRS, a
 * comma-separated list of the Boolean ones, which get Boolean calls). SUBSTEP_VR: value reference
 * of solver.substep, raised to 1 s to make a step diverge (rollback path; "diverged: yes" in the
 * output when it did). Exit status 0 when every
 * call returned the status the FMI standard and the FMU's documentation promise, 1 otherwise
 * (the failing check is printed), 2 on a usage or loading problem.
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h"
#include "fmi3FunctionTypes.h"

static int failures = 0;
static unsigned long messages = 0;
static int diverged = 0;   /* the 1 s sub-step run diverged (and was recovered from) */
static unsigned nBool = 0;          /* the Boolean value references (BOOLEAN_VRS) */
static unsigned boolVr[256];

static int isBoolean(unsigned vr) {
    for (unsigned i = 0; i < nBool; i++)
        if (boolVr[i] == vr) return 1;
    return 0;
}

#define CHECK(cond)                                                                   \
    do {                                                                              \
        if (!(cond)) {                                                                \
            fprintf(stderr, "check failed (line %d): %s\n", __LINE__, #cond);         \
            failures++;                                                               \
        }                                                                             \
    } while (0)

#define LOAD(T, name)                                                                 \
    T *name = (T *)dlsym(lib, #name);                                                 \
    if (!name) { fprintf(stderr, "missing symbol " #name "\n"); return 2; }

static void logger2(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                 fmi2String category, fmi2String message, ...) {
    (void)env; (void)name; (void)status; (void)category; (void)message;
    messages++;
}

static void logger3(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category,
                 fmi3String message) {
    (void)env; (void)status; (void)category; (void)message;
    messages++;
}

static int run2(void *lib, const char *token, unsigned nvars, int nsteps,
                fmi2ValueReference substepVr) {
    LOAD(fmi2InstantiateTYPE, fmi2Instantiate)
    LOAD(fmi2FreeInstanceTYPE, fmi2FreeInstance)
    LOAD(fmi2SetupExperimentTYPE, fmi2SetupExperiment)
    LOAD(fmi2EnterInitializationModeTYPE, fmi2EnterInitializationMode)
    LOAD(fmi2ExitInitializationModeTYPE, fmi2ExitInitializationMode)
    LOAD(fmi2TerminateTYPE, fmi2Terminate)
    LOAD(fmi2ResetTYPE, fmi2Reset)
    LOAD(fmi2GetRealTYPE, fmi2GetReal)
    LOAD(fmi2SetRealTYPE, fmi2SetReal)
    LOAD(fmi2DoStepTYPE, fmi2DoStep)
    LOAD(fmi2GetFMUstateTYPE, fmi2GetFMUstate)
    LOAD(fmi2SetFMUstateTYPE, fmi2SetFMUstate)
    LOAD(fmi2FreeFMUstateTYPE, fmi2FreeFMUstate)
    LOAD(fmi2SerializedFMUstateSizeTYPE, fmi2SerializedFMUstateSize)
    LOAD(fmi2SerializeFMUstateTYPE, fmi2SerializeFMUstate)
    LOAD(fmi2DeSerializeFMUstateTYPE, fmi2DeSerializeFMUstate)
    LOAD(fmi2SetDebugLoggingTYPE, fmi2SetDebugLogging)

    fmi2CallbackFunctions cb = {logger2, calloc, free, NULL, NULL};
    double *a = calloc(nvars, sizeof(double)), *b = calloc(nvars, sizeof(double));
    fmi2ValueReference *vr = calloc(nvars, sizeof(fmi2ValueReference));
    unsigned nAll = nvars;
    nvars = 0;
    for (unsigned i = 0; i < nAll; i++)
        if (!isBoolean(i)) vr[nvars++] = i;
    LOAD(fmi2GetBooleanTYPE, fmi2GetBoolean)
    LOAD(fmi2SetBooleanTYPE, fmi2SetBoolean)

    fmi2Component c = fmi2Instantiate("memcheck", fmi2CoSimulation, token, NULL, &cb, fmi2False,
                                      fmi2True);
    CHECK(c != NULL);
    if (!c) return 1;
    CHECK(fmi2Instantiate("x", fmi2CoSimulation, "{wrong}", NULL, &cb, 0, 1) == NULL);
    CHECK(fmi2SetDebugLogging(c, fmi2True, 0, NULL) == fmi2OK);
    CHECK(fmi2DoStep(c, 0, 1e-3, fmi2True) == fmi2Error);            /* before initialisation */
    CHECK(fmi2GetReal(c, NULL, 0, NULL) == fmi2Error);               /* not in Instantiated */
    CHECK(fmi2SetReal(c, NULL, 0, NULL) == fmi2OK);                  /* nothing to set */
    CHECK(fmi2SetReal(c, NULL, 1, a) == fmi2Error);                  /* NULL array */
    for (unsigned i = 0; i < nvars; i++) {                           /* each alone; most refuse */
        double bad[3] = {NAN, INFINITY, -INFINITY};
        for (int k = 0; k < 3; k++) fmi2SetReal(c, &vr[i], 1, &bad[k]);
    }
    CHECK(fmi2SetupExperiment(c, fmi2False, 0, 0, fmi2False, 0) == fmi2OK);
    CHECK(fmi2EnterInitializationMode(c) == fmi2OK);
    CHECK(fmi2GetReal(c, vr, nvars, a) <= fmi2Warning);              /* consistent start */
    CHECK(fmi2ExitInitializationMode(c) == fmi2OK);
    if (nBool) {                                                     /* the Boolean inputs */
        fmi2Boolean flags[256];
        CHECK(fmi2GetBoolean(c, boolVr, nBool, flags) == fmi2OK);
        CHECK(fmi2SetBoolean(c, boolVr, nBool, flags) == fmi2OK);
        CHECK(fmi2GetReal(c, boolVr, 1, a) == fmi2Error);           /* a Boolean, not a Real */
        CHECK(fmi2GetBoolean(c, vr, 1, flags) == fmi2Error);        /* a Real, not a Boolean */
        CHECK(fmi2SetBoolean(c, NULL, 1, flags) == fmi2Error);
    }

    fmi2FMUstate s0 = NULL, s1 = NULL;
    CHECK(fmi2GetFMUstate(c, &s0) == fmi2OK);
    double t = 0;
    for (int k = 0; k < nsteps; k++, t += 1e-3)
        CHECK(fmi2DoStep(c, t, 1e-3, k % 2 ? fmi2True : fmi2False) == fmi2OK);
    CHECK(fmi2GetReal(c, vr, nvars, a) <= fmi2Warning);
    CHECK(fmi2GetReal(c, vr, 0, NULL) == fmi2OK);
    CHECK(fmi2GetReal(c, NULL, 1, a) == fmi2Error);
    CHECK(fmi2GetFMUstate(c, &s1) == fmi2OK);
    CHECK(fmi2GetFMUstate(c, &s1) == fmi2OK);                        /* reuse the buffer */

    size_t size = 0;
    CHECK(fmi2SerializedFMUstateSize(c, s1, &size) == fmi2OK && size > 0);
    fmi2Byte *buf = malloc(size);
    CHECK(fmi2SerializeFMUstate(c, s1, buf, size) == fmi2OK);
    CHECK(fmi2SerializeFMUstate(c, s1, buf, size - 1) == fmi2Error);
    fmi2FMUstate s2 = NULL;
    CHECK(fmi2DeSerializeFMUstate(c, buf, size, &s2) == fmi2OK);
    CHECK(fmi2DeSerializeFMUstate(c, buf, size, &s2) == fmi2OK);     /* into an existing one */
    CHECK(fmi2DeSerializeFMUstate(c, buf, size - 1, &s2) == fmi2Error);
    buf[size - 1] ^= 0x7f;                                           /* corrupt the data */
    fmi2DeSerializeFMUstate(c, buf, size, &s2);
    free(buf);

    CHECK(fmi2DoStep(c, t, -1.0, fmi2True) == fmi2Error);
    CHECK(fmi2DoStep(c, t, NAN, fmi2True) == fmi2Error);
    CHECK(fmi2DoStep(c, t + 1.0, 1e-3, fmi2True) == fmi2Error);      /* wrong time */
    CHECK(fmi2SetFMUstate(c, s0) == fmi2OK);                          /* back to t = 0 */
    t = 0;
    for (int k = 0; k < nsteps; k++, t += 1e-3) CHECK(fmi2DoStep(c, t, 1e-3, fmi2False) == fmi2OK);
    CHECK(fmi2GetReal(c, vr, nvars, b) <= fmi2Warning);
    CHECK(memcmp(a, b, nvars * sizeof(double)) == 0);               /* restore reproduces */
    CHECK(fmi2SetFMUstate(c, s2) == fmi2OK);

    /* a diverging step (1 s sub-steps): Error, rollback, only recovery allowed */
    const double huge = 1.0, small = 5e-4;
    CHECK(fmi2GetFMUstate(c, &s1) == fmi2OK);
    double tau = 0;
    CHECK(fmi2GetReal(c, &vr[0], 1, &tau) == fmi2OK);
    CHECK(fmi2SetReal(c, &substepVr, 1, &huge) == fmi2OK);
    fmi2Status st = fmi2OK;
    for (int k = 0; k < 200 && st == fmi2OK; k++, tau += 1.0) st = fmi2DoStep(c, tau, 1.0, 1);
    CHECK(st == fmi2OK || st == fmi2Error);
    if (st == fmi2Error) {
        diverged = 1;
        CHECK(fmi2GetReal(c, vr, nvars, b) <= fmi2Warning);
        CHECK(fmi2DoStep(c, tau, 1e-3, 1) == fmi2Error);
    }
    CHECK(fmi2SetFMUstate(c, s1) == fmi2OK);
    CHECK(fmi2SetReal(c, &substepVr, 1, &small) == fmi2OK);

    CHECK(fmi2Terminate(c) == fmi2OK);
    CHECK(fmi2GetReal(c, vr, nvars, b) <= fmi2Warning);              /* readable after it */
    CHECK(fmi2DoStep(c, t, 1e-3, fmi2True) == fmi2Error);
    CHECK(fmi2Terminate(c) == fmi2Error);

    CHECK(fmi2Reset(c) == fmi2OK);                                   /* re-run from scratch */
    CHECK(fmi2SetupExperiment(c, fmi2False, 0, 0, fmi2False, 0) == fmi2OK);
    CHECK(fmi2EnterInitializationMode(c) == fmi2OK);
    CHECK(fmi2ExitInitializationMode(c) == fmi2OK);
    t = 0;
    for (int k = 0; k < nsteps; k++, t += 1e-3) CHECK(fmi2DoStep(c, t, 1e-3, fmi2True) == fmi2OK);
    CHECK(fmi2GetReal(c, vr, nvars, b) <= fmi2Warning);
    CHECK(memcmp(a, b, nvars * sizeof(double)) == 0);               /* reset reproduces */

    CHECK(fmi2FreeFMUstate(c, &s0) == fmi2OK && s0 == NULL);
    CHECK(fmi2FreeFMUstate(c, &s0) == fmi2OK);                       /* freeing NULL is fine */
    fmi2FreeFMUstate(c, &s1);
    fmi2FreeFMUstate(c, &s2);
    fmi2FreeInstance(c);
    fmi2FreeInstance(NULL);
    free(a); free(b); free(vr);
    return 0;
}

static int run3(void *lib, const char *token, unsigned nvars, int nsteps,
                fmi3ValueReference substepVr) {
    LOAD(fmi3InstantiateCoSimulationTYPE, fmi3InstantiateCoSimulation)
    LOAD(fmi3FreeInstanceTYPE, fmi3FreeInstance)
    LOAD(fmi3EnterInitializationModeTYPE, fmi3EnterInitializationMode)
    LOAD(fmi3ExitInitializationModeTYPE, fmi3ExitInitializationMode)
    LOAD(fmi3TerminateTYPE, fmi3Terminate)
    LOAD(fmi3ResetTYPE, fmi3Reset)
    LOAD(fmi3GetFloat64TYPE, fmi3GetFloat64)
    LOAD(fmi3SetFloat64TYPE, fmi3SetFloat64)
    LOAD(fmi3GetBooleanTYPE, fmi3GetBoolean)
    LOAD(fmi3DoStepTYPE, fmi3DoStep)
    LOAD(fmi3GetFMUStateTYPE, fmi3GetFMUState)
    LOAD(fmi3SetFMUStateTYPE, fmi3SetFMUState)
    LOAD(fmi3FreeFMUStateTYPE, fmi3FreeFMUState)
    LOAD(fmi3SerializedFMUStateSizeTYPE, fmi3SerializedFMUStateSize)
    LOAD(fmi3SerializeFMUStateTYPE, fmi3SerializeFMUState)
    LOAD(fmi3DeserializeFMUStateTYPE, fmi3DeserializeFMUState)

    double *a = calloc(nvars, sizeof(double)), *b = calloc(nvars, sizeof(double));
    fmi3ValueReference *vr = calloc(nvars, sizeof(fmi3ValueReference));
    unsigned nAll = nvars;
    nvars = 0;
    for (unsigned i = 0; i < nAll; i++)
        if (!isBoolean(i)) vr[nvars++] = i;
    LOAD(fmi3SetBooleanTYPE, fmi3SetBoolean)
    fmi3Boolean ev, term, early;
    fmi3Float64 last;

    fmi3Instance c = fmi3InstantiateCoSimulation("memcheck", token, NULL, fmi3False, fmi3True,
                                                 fmi3False, fmi3False, NULL, 0, NULL, logger3, NULL);
    CHECK(c != NULL);
    if (!c) return 1;
    CHECK(fmi3InstantiateCoSimulation("x", "{wrong}", NULL, 0, 1, 0, 0, NULL, 0, NULL, logger3,
                                      NULL) == NULL);
    CHECK(fmi3GetFloat64(c, vr, nvars, a, nvars) <= fmi3Warning);    /* Instantiated: x0(p) */
    CHECK(fmi3GetFloat64(c, NULL, 0, NULL, 0) == fmi3OK);
    CHECK(fmi3GetFloat64(c, vr, 1, a, 2) == fmi3Error);              /* nValues mismatch */
    CHECK(fmi3SetFloat64(c, NULL, 1, a, 1) == fmi3Error);
    fmi3Boolean flag;
    CHECK(fmi3GetBoolean(c, vr, 1, &flag, 1) == fmi3Error);          /* not a Boolean variable */
    if (nBool) {                                                     /* the Boolean inputs */
        fmi3Boolean flags[256];
        CHECK(fmi3GetBoolean(c, boolVr, nBool, flags, nBool) == fmi3OK);
        CHECK(fmi3SetBoolean(c, boolVr, nBool, flags, nBool) == fmi3OK);
        CHECK(fmi3SetBoolean(c, boolVr, nBool, flags, nBool + 1) == fmi3Error);
        CHECK(fmi3GetFloat64(c, boolVr, 1, a, 1) == fmi3Error);
    }
    for (unsigned i = 0; i < nvars; i++) {
        double bad[3] = {NAN, -INFINITY, INFINITY};
        for (int k = 0; k < 3; k++) fmi3SetFloat64(c, &vr[i], 1, &bad[k], 1);
    }
    CHECK(fmi3DoStep(c, 0, 1e-3, 1, &ev, &term, &early, &last) == fmi3Error);
    CHECK(fmi3EnterInitializationMode(c, fmi3False, 0, 0, fmi3False, 0) == fmi3OK);
    CHECK(fmi3ExitInitializationMode(c) == fmi3OK);
    CHECK(fmi3DoStep(c, 0, 1e-3, 1, NULL, &term, &early, &last) == fmi3Error);  /* NULL out */

    fmi3FMUState s0 = NULL, s1 = NULL, s2 = NULL;
    CHECK(fmi3GetFMUState(c, &s0) == fmi3OK);
    double t = 0;
    for (int k = 0; k < nsteps; k++, t += 1e-3)
        CHECK(fmi3DoStep(c, t, 1e-3, k % 2, &ev, &term, &early, &last) == fmi3OK);
    CHECK(fmi3GetFloat64(c, vr, nvars, a, nvars) <= fmi3Warning);
    CHECK(fmi3GetFMUState(c, &s1) == fmi3OK);
    CHECK(fmi3GetFMUState(c, &s1) == fmi3OK);
    size_t size = 0;
    CHECK(fmi3SerializedFMUStateSize(c, s1, &size) == fmi3OK && size > 0);
    fmi3Byte *buf = malloc(size);
    CHECK(fmi3SerializeFMUState(c, s1, buf, size) == fmi3OK);
    CHECK(fmi3DeserializeFMUState(c, buf, size, &s2) == fmi3OK);
    CHECK(fmi3DeserializeFMUState(c, buf, size, &s2) == fmi3OK);
    CHECK(fmi3DeserializeFMUState(c, buf, 3, &s2) == fmi3Error);
    free(buf);

    CHECK(fmi3DoStep(c, t, 0.0, 1, &ev, &term, &early, &last) == fmi3Error);
    CHECK(fmi3DoStep(c, t, INFINITY, 1, &ev, &term, &early, &last) == fmi3Error);
    CHECK(fmi3SetFMUState(c, s0) == fmi3OK);
    t = 0;
    for (int k = 0; k < nsteps; k++, t += 1e-3)
        CHECK(fmi3DoStep(c, t, 1e-3, 0, &ev, &term, &early, &last) == fmi3OK);
    CHECK(fmi3GetFloat64(c, vr, nvars, b, nvars) <= fmi3Warning);
    CHECK(memcmp(a, b, nvars * sizeof(double)) == 0);
    CHECK(fmi3SetFMUState(c, s2) == fmi3OK);

    /* a diverging step (1 s sub-steps): Error, rollback, only recovery allowed */
    const double huge = 1.0, small = 5e-4;
    CHECK(fmi3GetFMUState(c, &s1) == fmi3OK);
    double tau = 0;
    CHECK(fmi3GetFloat64(c, &vr[0], 1, &tau, 1) == fmi3OK);
    CHECK(fmi3SetFloat64(c, &substepVr, 1, &huge, 1) == fmi3OK);
    fmi3Status st = fmi3OK;
    for (int k = 0; k < 200 && st == fmi3OK; k++, tau += 1.0)
        st = fmi3DoStep(c, tau, 1.0, 1, &ev, &term, &early, &last);
    CHECK(st == fmi3OK || st == fmi3Error);
    if (st == fmi3Error) {
        diverged = 1;
        CHECK(fmi3GetFloat64(c, vr, nvars, b, nvars) <= fmi3Warning);
        CHECK(fmi3DoStep(c, tau, 1e-3, 1, &ev, &term, &early, &last) == fmi3Error);
    }
    CHECK(fmi3SetFMUState(c, s1) == fmi3OK);
    CHECK(fmi3SetFloat64(c, &substepVr, 1, &small, 1) == fmi3OK);

    CHECK(fmi3Terminate(c) == fmi3OK);
    CHECK(fmi3GetFloat64(c, vr, nvars, b, nvars) <= fmi3Warning);
    CHECK(fmi3DoStep(c, t, 1e-3, 1, &ev, &term, &early, &last) == fmi3Error);
    CHECK(fmi3Reset(c) == fmi3OK);
    CHECK(fmi3EnterInitializationMode(c, fmi3False, 0, 0, fmi3False, 0) == fmi3OK);
    CHECK(fmi3ExitInitializationMode(c) == fmi3OK);
    t = 0;
    for (int k = 0; k < nsteps; k++, t += 1e-3)
        CHECK(fmi3DoStep(c, t, 1e-3, 1, &ev, &term, &early, &last) == fmi3OK);
    CHECK(fmi3GetFloat64(c, vr, nvars, b, nvars) <= fmi3Warning);
    CHECK(memcmp(a, b, nvars * sizeof(double)) == 0);

    fmi3FreeFMUState(c, &s0);
    fmi3FreeFMUState(c, &s1);
    fmi3FreeFMUState(c, &s2);
    CHECK(fmi3FreeFMUState(c, &s2) == fmi3OK);
    fmi3FreeInstance(c);
    fmi3FreeInstance(NULL);
    free(a); free(b); free(vr);
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 7 && argc != 8) {
        fprintf(stderr, "usage: %s 2|3 LIB TOKEN NVARS NSTEPS SUBSTEP_VR [BOOLEAN_VRS]\n", argv[0]);
        return 2;
    }
    if (argc == 8)
        for (char *tok = strtok(argv[7], ","); tok && nBool < 256; tok = strtok(NULL, ","))
            boolVr[nBool++] = (unsigned)strtoul(tok, NULL, 10);
    void *lib = dlopen(argv[2], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "%s\n", dlerror()); return 2; }
    const unsigned nvars = (unsigned)atoi(argv[4]);
    const int nsteps = atoi(argv[5]);
    const unsigned substepVr = (unsigned)atoi(argv[6]);
    const int rc = argv[1][0] == '2' ? run2(lib, argv[3], nvars, nsteps, substepVr)
                                     : run3(lib, argv[3], nvars, nsteps, substepVr);
    dlclose(lib);
    if (rc) return rc;
    printf("checks failed: %d, messages logged: %lu, diverged: %s\n", failures, messages,
           diverged ? "yes" : "no");
    return failures ? 1 : 0;
}
