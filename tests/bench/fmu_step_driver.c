/*
 * Benchmark driver: loads an FMI 2.0 Co-Simulation binary with dlopen and loops fmi2DoStep with
 * no Python in the loop. Used by bench_fmu.py (compiled there at bench time).
 *
 *   fmu_step_driver LIB GUID H NSTEPS OUT_VRS OUT_FILE [k:vr=value ...]
 *
 * OUT_VRS: comma-separated value references recorded after every step (fmi2GetReal, as a master
 * reading its outputs would) and written to OUT_FILE as raw float64 rows, after the timed loop.
 * k:vr=value sets a Real before step k (k = 0: before initialisation ends, i.e. parameters);
 * k:bVR=value sets a Boolean (value != 0: true), e.g. a motor's enable.
 * Prints "ns_per_step <t> cpu_ns_per_step <c>": CLOCK_MONOTONIC (wall) and
 * CLOCK_PROCESS_CPUTIME_ID (this process's CPU time, less disturbed by a loaded machine) over the
 * whole stepping loop.
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi2Functions.h"

typedef struct { long step; fmi2ValueReference vr; double value; int boolean; } Setting;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    (void)env; (void)name; (void)category;
    if (status >= fmi2Error) fprintf(stderr, "FMU: %s\n", message);
}

static fmi2Status apply(fmi2SetRealTYPE *setReal, fmi2SetBooleanTYPE *setBoolean, fmi2Component c,
                        const Setting *s) {
    if (!s->boolean) return setReal(c, &s->vr, 1, &s->value);
    const fmi2Boolean b = s->value != 0 ? fmi2True : fmi2False;
    return setBoolean(c, &s->vr, 1, &b);
}

#define LOAD(T, name) T name = (T)dlsym(lib, #name); if (!name) { fprintf(stderr, "missing " #name "\n"); return 2; }

int main(int argc, char **argv) {
    if (argc < 7) {
        fprintf(stderr, "usage: %s LIB GUID H NSTEPS OUT_VRS OUT_FILE [k:vr=value ...]\n", argv[0]);
        return 2;
    }
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "%s\n", dlerror()); return 2; }
    LOAD(fmi2InstantiateTYPE *, fmi2Instantiate)
    LOAD(fmi2SetupExperimentTYPE *, fmi2SetupExperiment)
    LOAD(fmi2EnterInitializationModeTYPE *, fmi2EnterInitializationMode)
    LOAD(fmi2ExitInitializationModeTYPE *, fmi2ExitInitializationMode)
    LOAD(fmi2SetRealTYPE *, fmi2SetReal)
    LOAD(fmi2SetBooleanTYPE *, fmi2SetBoolean)
    LOAD(fmi2GetRealTYPE *, fmi2GetReal)
    LOAD(fmi2DoStepTYPE *, fmi2DoStep)
    LOAD(fmi2FreeInstanceTYPE *, fmi2FreeInstance)

    const double h = atof(argv[3]);
    const long n = atol(argv[4]);
    fmi2ValueReference out[256];
    size_t nOut = 0;
    for (char *tok = strtok(argv[5], ","); tok && nOut < 256; tok = strtok(NULL, ","))
        out[nOut++] = (fmi2ValueReference)strtoul(tok, NULL, 10);
    const int nSet = argc - 7;
    Setting *set = calloc((size_t)(nSet > 0 ? nSet : 1), sizeof(Setting));
    for (int i = 0; i < nSet; i++) {
        unsigned vr;
        if (sscanf(argv[7 + i], "%ld:b%u=%lf", &set[i].step, &vr, &set[i].value) == 3) {
            set[i].boolean = 1;
        } else if (sscanf(argv[7 + i], "%ld:%u=%lf", &set[i].step, &vr, &set[i].value) != 3) {
            fprintf(stderr, "bad setting %s\n", argv[7 + i]);
            return 2;
        }
        set[i].vr = vr;
    }
    double *rec = malloc(sizeof(double) * (size_t)(n + 1) * (nOut ? nOut : 1));

    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = fmi2Instantiate("bench", fmi2CoSimulation, argv[2], "", &cb, fmi2False, fmi2False);
    if (!c) return 3;
    for (int i = 0; i < nSet; i++)
        if (set[i].step == 0 && apply(fmi2SetReal, fmi2SetBoolean, c, &set[i]) != fmi2OK) return 3;
    if (fmi2SetupExperiment(c, fmi2False, 0, 0, fmi2False, 0) != fmi2OK) return 3;
    if (fmi2EnterInitializationMode(c) != fmi2OK || fmi2ExitInitializationMode(c) != fmi2OK) return 3;
    if (nOut && fmi2GetReal(c, out, nOut, rec) != fmi2OK) return 3;

    struct timespec t0, t1, c0, c1;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &c0);
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
        for (int i = 0; i < nSet; i++)
            if (set[i].step == k && k > 0) apply(fmi2SetReal, fmi2SetBoolean, c, &set[i]);
        if (fmi2DoStep(c, (double)k * h, h, fmi2True) != fmi2OK) {
            fprintf(stderr, "doStep failed at step %ld\n", k);
            return 4;
        }
        if (nOut) fmi2GetReal(c, out, nOut, rec + (size_t)(k + 1) * nOut);
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &c1);
    const double ns = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)n;
    const double cpu = ((double)(c1.tv_sec - c0.tv_sec) * 1e9 + (double)(c1.tv_nsec - c0.tv_nsec)) / (double)n;
    printf("ns_per_step %.3f cpu_ns_per_step %.3f\n", ns, cpu);

    FILE *f = fopen(argv[6], "wb");
    if (!f) return 5;
    fwrite(rec, sizeof(double), (size_t)(n + 1) * nOut, f);
    fclose(f);
    fmi2FreeInstance(c);
    free(rec);
    free(set);
    return 0;
}
