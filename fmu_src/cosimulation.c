/*
 * The fixed-step solver: one doStep is ceil(h / solver.substep) equal sub-steps of the
 * generated one-step integrator (the scheme is chosen at code generation, see
 * m03_plant/codegen.py). Inputs are held constant over the communication step, as FMI
 * Co-Simulation prescribes when input derivatives are not provided.
 */
#include <math.h>
#include <string.h>

#include "model.h"

/* Communication points of successive calls must match to this relative tolerance (importers
 * accumulate time in floating point). */
#define TIME_TOLERANCE 1e-9

/* A state beyond this magnitude is a diverging integration, not physics: the states are
 * positions (m, rad) and velocities (m/s, rad/s) of a robot and its motors, effect states in the
 * same units (N, rad). 1e6 is 1000 km, or 55 hours of a rotor spinning at the AK80-9's 50 rad/s
 * limit, or a speed 2e4 times that limit: no run of these plants gets there, while a diverging
 * one (a sub-step past the stability limit grows by orders of magnitude per step) passes it long
 * before it overflows to inf — with solver.substep 0.05 s and a stiff end stop the base used to
 * reach 3e9 m with status OK. A model may set its own bound in config.h. */
#ifndef MODEL_STATE_BOUND
#define MODEL_STATE_BOUND 1e6
#endif

static int firstBeyond(const double *v, size_t n, double bound) {
    for (size_t i = 0; i < n; i++)
        if (!(fabs(v[i]) <= bound)) return (int)i;
    return -1;
}

Status doStep(ModelInstance *comp, const char *function, double currentTime, double h) {
    const double t0 = comp->d.time;

    if (!isfinite(currentTime) || !isfinite(h)) {
        logMessage(comp, Error, LogError,
                   "%s: communication point %g and step size %g must be finite", function,
                   currentTime, h);
        return Error;
    }
    if (!(h > 0)) {
        logMessage(comp, Error, LogError, "%s: step size %g is not positive", function, h);
        return Error;
    }
    if (fabs(currentTime - t0) > TIME_TOLERANCE * fmax(1.0, fabs(t0))) {
        logMessage(comp, Error, LogError,
                   "%s: communication point %.17g does not match the FMU's time %.17g",
                   function, currentTime, t0);
        return Error;
    }
    const double tEnd = t0 + h;
    if (tEnd == t0) {
        logMessage(comp, Error, LogError,
                   "%s: step size %g is too small to advance time %.17g in double precision",
                   function, h, t0);
        return Error;
    }
    if (comp->stopTimeDefined &&
        tEnd > comp->stopTime + TIME_TOLERANCE * fmax(1.0, fabs(comp->stopTime))) {
        logMessage(comp, Error, LogError, "%s: step to %.17g would pass the stop time %.17g",
                   function, tEnd, comp->stopTime);
        return Error;
    }
    const double hMax = comp->d.solver[SOLVER_SUBSTEP];
    /* The tolerance keeps h = k * hMax (up to rounding) at exactly k sub-steps. */
    const double ratio = ceil(h / hMax * (1.0 - 1e-12));
    if (ratio > (double)MAX_SUBSTEPS_PER_DOSTEP) {
        logMessage(comp, Error, LogError,
                   "%s: step size %g is absurd: it needs %.3g sub-steps of solver.substep = %g s "
                   "(at most %llu per call); use a shorter communication step", function, h,
                   ratio, hMax, (unsigned long long)MAX_SUBSTEPS_PER_DOSTEP);
        return Error;
    }
    const uint64_t n = ratio < 1 ? 1 : (uint64_t)ratio;
    const double dt = h / (double)n;

    double x[ARRAY_LEN(NX)], xNext[ARRAY_LEN(NX)];
    memcpy(x, comp->d.x, sizeof(x));
    for (uint64_t k = 0; k < n; k++) {
        if (modelStep(comp, x, dt, xNext) != 0) {
            logMessage(comp, Error, LogError,
                       "%s: the model core failed in sub-step %llu at t = %.17g; state rolled "
                       "back to t = %.17g", function, (unsigned long long)k,
                       t0 + (double)k * dt, t0);
            comp->d.state = StepFailed;
            return Error;
        }
        const int bad = firstBeyond(xNext, NX, MODEL_STATE_BOUND);   /* NaN and inf too */
        if (bad >= 0) {
            logMessage(comp, Error, LogError,
                       "%s: the state diverged: %s = %g after sub-step %llu at t = %.17g (%s); "
                       "state rolled back to t = %.17g (reduce solver.substep or check the "
                       "inputs and parameters)", function, nameOf(StoreState, (size_t)bad),
                       xNext[bad], (unsigned long long)k, t0 + (double)(k + 1) * dt,
                       isfinite(xNext[bad]) ? "physically absurd: beyond " xstr(MODEL_STATE_BOUND)
                                            : "not finite", t0);
            comp->d.state = StepFailed;
            return Error;
        }
        memcpy(x, xNext, sizeof(x));
    }
    memcpy(comp->d.x, x, sizeof(x));
    comp->d.time = currentTime + h;   /* the importer's clock, so no drift between the two */
    comp->d.nSubsteps += n;
    comp->outputsValid = false;
    return OK;
}
