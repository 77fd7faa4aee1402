/*
 * Model instance: life cycle, value access with validation, FMU-state snapshots and logging.
 * Shared by the FMI 2 and FMI 3 layers; knows nothing of either standard.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"

/* ---- logging ------------------------------------------------------------------------------ */

static const char *categoryName(LogCategory category) {
    switch (category) {
        case LogEvents:  return "logEvents";
        case LogWarning: return "logStatusWarning";
        default:         return "logStatusError";
    }
}

void logMessage(ModelInstance *comp, Status status, LogCategory category, const char *fmt, ...) {
    if (!comp || !comp->logSink) return;
    if (category != LogError && !(comp->logCategories & category)) return;
    char message[1024];
    va_list args;
    va_start(args, fmt);
    vsnprintf(message, sizeof(message), fmt, args);
    va_end(args);
    comp->logSink(comp, status, categoryName(category), message);
}

Status instanceSetDebugLogging(ModelInstance *comp, bool loggingOn, size_t nCategories,
                               const char *const categories[]) {
    if (!loggingOn) {
        comp->logCategories = 0;
        return OK;
    }
    if (nCategories == 0 || !categories) {
        comp->logCategories = LogEvents | LogWarning | LogError;
        return OK;
    }
    unsigned mask = 0;
    for (size_t i = 0; i < nCategories; i++) {
        const char *c = categories[i];
        if (!c) {
            logMessage(comp, Error, LogError, "setDebugLogging: category %zu is NULL", i);
            return Error;
        } else if (!strcmp(c, "logEvents")) {
            mask |= LogEvents;
        } else if (!strcmp(c, "logStatusWarning")) {
            mask |= LogWarning;
        } else if (!strcmp(c, "logStatusError")) {
            mask |= LogError;
        } else {
            logMessage(comp, Error, LogError,
                       "setDebugLogging: unknown log category \"%s\" (known: logEvents, "
                       "logStatusWarning, logStatusError)", c);
            return Error;
        }
    }
    comp->logCategories = mask;
    return OK;
}

/* ---- life cycle ----------------------------------------------------------------------------- */

static void setStartValues(ModelInstance *comp) {
    memset(&comp->d, 0, sizeof(comp->d));
    comp->d.state = Instantiated;
    for (size_t vr = 0; vr < N_VARIABLES; vr++) {
        const VariableInfo *v = &modelVariables[vr];
        switch (v->storage) {
            case StoreInput:     comp->d.u[v->index] = v->start; break;
            case StoreParameter: comp->d.p[v->index] = v->start; break;
            case StoreSolver:    comp->d.solver[v->index] = v->start; break;
            default: break;
        }
    }
    comp->startTime = 0;
    comp->stopTimeDefined = false;
    comp->stopTime = 0;
    comp->outputsValid = false;
}

ModelInstance *instanceCreate(const char *instanceName, void *environment,
                              GenericFunction fmiLogger, LogSink sink, bool loggingOn) {
    ModelInstance *comp = calloc(1, sizeof(ModelInstance));
    if (!comp) return NULL;
    const char *name = instanceName ? instanceName : "";
    comp->instanceName = malloc(strlen(name) + 1);
    if (!comp->instanceName) {
        free(comp);
        return NULL;
    }
    strcpy(comp->instanceName, name);
    comp->environment = environment;
    comp->fmiLogger = fmiLogger;
    comp->logSink = sink;
    comp->logCategories = loggingOn ? (LogEvents | LogWarning | LogError) : 0;
    setStartValues(comp);
    return comp;
}

void instanceFree(ModelInstance *comp) {
    if (!comp) return;
    free(comp->instanceName);
    free(comp);
}

void instanceReset(ModelInstance *comp) {
    setStartValues(comp);
    logMessage(comp, OK, LogEvents, "reset to start values");
}

/* ---- argument and state checks ------------------------------------------------------------- */

static const char *stateName(ModelState s) {
    switch (s) {
        case Instantiated:       return "Instantiated";
        case InitializationMode: return "Initialization Mode";
        case StepMode:           return "Step Mode";
        case StepFailed:         return "Step Failed (after an error in doStep)";
        case Terminated:         return "Terminated";
        default:                 return "unknown";
    }
}

Status checkState(ModelInstance *comp, const char *function, unsigned mask) {
    if (comp->d.state & mask) return OK;
    char allowed[200] = "";
    for (unsigned bit = 1; bit <= Terminated; bit <<= 1) {
        if (mask & bit) {
            if (allowed[0]) strncat(allowed, ", ", sizeof(allowed) - strlen(allowed) - 1);
            strncat(allowed, stateName((ModelState)bit), sizeof(allowed) - strlen(allowed) - 1);
        }
    }
    logMessage(comp, Error, LogError, "%s must not be called in state %s (allowed in: %s)",
               function, stateName(comp->d.state), allowed[0] ? allowed : "no state");
    return Error;
}

Status checkNotNull(ModelInstance *comp, const char *function, const char *argument,
                    const void *p) {
    if (p) return OK;
    logMessage(comp, Error, LogError, "%s: argument %s must not be NULL", function, argument);
    return Error;
}

/* ---- model core calls ----------------------------------------------------------------------- */

static int callCore(ModelInstance *comp,
                    int (*f)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int),
                    const double *a0, const double *a1, const double *a2, const double *a3,
                    double *r0) {
    /* MODEL_SZ_ARG >= 4 (the step function takes x, u, p, h); unused slots are ignored. */
    comp->arg[0] = a0;
    comp->arg[1] = a1;
    comp->arg[2] = a2;
    comp->arg[3] = a3;
    comp->res[0] = r0;
    return f(comp->arg, comp->res, comp->iw, comp->w, 0);
}

int firstNonFinite(const double *v, size_t n) {
    for (size_t i = 0; i < n; i++)
        if (!isfinite(v[i])) return (int)i;
    return -1;
}

const char *nameOf(Storage storage, size_t index) {
    for (size_t vr = 0; vr < N_VARIABLES; vr++)
        if (modelVariables[vr].storage == storage && modelVariables[vr].index == index)
            return modelVariables[vr].name;
    return "?";
}

/* Computes x0(p) into x; Error (logged) if the core fails or the result is not finite. */
static Status computeInitialState(ModelInstance *comp, double *x) {
    if (callCore(comp, MODEL_INITIAL_STATE, comp->d.p, NULL, NULL, NULL, x) != 0) {
        logMessage(comp, Error, LogError, "initial state: the model core failed");
        return Error;
    }
    const int bad = firstNonFinite(x, NX);
    if (bad >= 0) {
        logMessage(comp, Error, LogError,
                   "initial state: state %s is not finite (%g) for the given parameters",
                   nameOf(StoreState, (size_t)bad), x[bad]);
        return Error;
    }
    return OK;
}

int modelStep(ModelInstance *comp, const double *x, double h, double *xNext) {
    return callCore(comp, MODEL_STEP, x, comp->d.u, comp->d.p, &h, xNext);
}

/* Before initialisation the state is the consistent start x0(p); afterwards the integrated one. */
static Status currentState(ModelInstance *comp, const double **x, double *scratch) {
    if (comp->d.state & (Instantiated | InitializationMode)) {
        if (computeInitialState(comp, scratch) != OK) return Error;
        *x = scratch;
    } else {
        *x = comp->d.x;
    }
    return OK;
}

static Status updateOutputs(ModelInstance *comp) {
    if (comp->outputsValid) return OK;
    double scratch[ARRAY_LEN(NX)];
    const double *x = NULL;
    if (currentState(comp, &x, scratch) != OK) return Error;
    if (callCore(comp, MODEL_OUTPUTS, x, comp->d.u, comp->d.p, NULL, comp->y) != 0) {
        logMessage(comp, Error, LogError, "outputs: the model core failed");
        return Error;
    }
    comp->outputsValid = true;
    const int bad = firstNonFinite(comp->y, NY);
    if (bad >= 0) {   /* delivered as computed, but never silently */
        logMessage(comp, Warning, LogWarning, "t = %.17g: output %s is not finite (%g)",
                   comp->d.time, nameOf(StoreOutput, (size_t)bad), comp->y[bad]);
        comp->outputsValid = false;   /* warn again on the next read */
        return Warning;
    }
    return OK;
}

/* ---- value access ---------------------------------------------------------------------------- */

static const char *typeName(VariableType type) {
    return type == TypeBoolean ? "Boolean" : "Float64";
}

/* The Error (logged) of a value reference that is not one of this model's of the given type. */
static Status valueReferenceError(ModelInstance *comp, const char *function, uint32_t vr,
                                  VariableType type) {
    if (vr >= N_VARIABLES)
        logMessage(comp, Error, LogError,
                   "%s: unknown value reference %u (this model has 0..%u)", function,
                   (unsigned)vr, (unsigned)(N_VARIABLES - 1));
    else
        logMessage(comp, Error, LogError,
                   "%s: variable %s (vr %u) is a %s, not a %s: use the %s functions", function,
                   modelVariables[vr].name, (unsigned)vr, typeName(modelVariables[vr].type),
                   typeName(type), typeName(modelVariables[vr].type));
    return Error;
}

/* Error (logged) unless vr is a value reference of this model of the given type. (The check
 * alone, inlined where values are read and set; the error's message apart.) */
static inline Status checkValueReference(ModelInstance *comp, const char *function, uint32_t vr,
                                         VariableType type) {
    if (vr < N_VARIABLES && modelVariables[vr].type == type) return OK;
    return valueReferenceError(comp, function, vr, type);
}

Status getBoolean(ModelInstance *comp, const char *function, uint32_t vr, bool *value) {
    if (checkValueReference(comp, function, vr, TypeBoolean) != OK) return Error;
    const VariableInfo *v = &modelVariables[vr];
    *value = v->storage == StoreInput && comp->d.u[v->index] > 0.5;
    return OK;
}

Status getFloat64Array(ModelInstance *comp, const char *function, const uint32_t vr[], size_t n,
                       double values[]) {
    /* (the state is taken once per call, not once per value) */
    double scratch[ARRAY_LEN(NX)];
    const double *x = NULL;    /* the current state, taken at the first state read */
    Status status = OK;
    for (size_t i = 0; i < n; i++) {
        if (checkValueReference(comp, function, vr[i], TypeFloat64) != OK) return Error;
        const VariableInfo *v = &modelVariables[vr[i]];
        switch (v->storage) {
            case StoreTime:      values[i] = comp->d.time; break;
            case StoreInput:     values[i] = comp->d.u[v->index]; break;
            case StoreParameter: values[i] = comp->d.p[v->index]; break;
            case StoreSolver:    values[i] = comp->d.solver[v->index]; break;
            case StoreOutput: {
                /* (per output read: outputs that are not finite are computed and warned about
                 * again at each, as they are not kept) */
                const Status s = updateOutputs(comp);
                if (s > Warning) return s;
                if (s > status) status = s;
                values[i] = comp->y[v->index];
                break;
            }
            case StoreState:
                if (x == NULL && currentState(comp, &x, scratch) != OK) return Error;
                values[i] = x[v->index];
                break;
            default:
                return Error;
        }
    }
    return status;
}

static Status setValue(ModelInstance *comp, const char *function, uint32_t vr, double value,
                       bool apply, VariableType type) {
    if (checkValueReference(comp, function, vr, type) != OK) return Error;
    const VariableInfo *v = &modelVariables[vr];
    const ModelState s = comp->d.state;

    switch (v->storage) {
        case StoreTime:
        case StoreOutput:
        case StoreState:
            logMessage(comp, Error, LogError, "%s: variable %s (vr %u) is %s and cannot be set",
                       function, v->name, (unsigned)vr,
                       v->storage == StoreTime ? "the independent variable"
                       : v->storage == StoreOutput ? "an output" : "a state");
            return Error;
        case StoreInput:
            if (!(s & (Instantiated | InitializationMode | StepMode))) {
                logMessage(comp, Error, LogError, "%s: input %s cannot be set in state %s",
                           function, v->name, stateName(s));
                return Error;
            }
            break;
        case StoreParameter:
        case StoreSolver:
            if (v->variability == Constant) {
                logMessage(comp, Error, LogError,
                           "%s: %s (vr %u) is a constant of this FMU (the value it was built "
                           "with) and cannot be set", function, v->name, (unsigned)vr);
                return Error;
            }
            if (v->variability == Fixed && !(s & (Instantiated | InitializationMode))) {
                logMessage(comp, Error, LogError,
                           "%s: parameter %s is fixed: set it before initialisation ends "
                           "(state is %s)", function, v->name, stateName(s));
                return Error;
            }
            if (v->variability == Tunable && !(s & (Instantiated | InitializationMode | StepMode))) {
                logMessage(comp, Error, LogError, "%s: parameter %s cannot be set in state %s",
                           function, v->name, stateName(s));
                return Error;
            }
            break;
    }
    if (!isfinite(value)) {
        logMessage(comp, Error, LogError, "%s: %s = %g is not finite; value not applied",
                   function, v->name, value);
        return Error;
    }
    Status status = OK;
    if (value < v->min || value > v->max) {
        if (v->storage != StoreInput) {
            logMessage(comp, Error, LogError,
                       "%s: %s = %.17g is outside its range [%g, %g]; value not applied",
                       function, v->name, value, v->min, v->max);
            return Error;
        }
        /* An input outside its range (the motors' MIT protocol ranges) is what a real motor
         * can never receive: its encoding clamps. So does the FMU, with a Warning (an Error
         * would stop an FMI 2 master for a command 1e-7 past the range). */
        const double clamped = value < v->min ? v->min : v->max;
        if (apply)
            logMessage(comp, Warning, LogWarning,
                       "%s: %s = %.17g is outside its range [%g, %g]; clamped to %g", function,
                       v->name, value, v->min, v->max, clamped);
        value = clamped;
        status = Warning;
    }
    if (!apply) return status;
    switch (v->storage) {
        case StoreInput:     comp->d.u[v->index] = value; break;
        case StoreParameter: comp->d.p[v->index] = value; break;
        case StoreSolver:    comp->d.solver[v->index] = value; break;
        default: break;
    }
    if (v->storage != StoreInput && (s & StepMode))
        logMessage(comp, OK, LogEvents, "t = %.9g: %s set to %.17g", comp->d.time, v->name, value);
    comp->outputsValid = false;
    return status;
}

Status setFloat64(ModelInstance *comp, const char *function, uint32_t vr, double value,
                  bool apply) {
    return setValue(comp, function, vr, value, apply, TypeFloat64);
}

Status setBooleanArray(ModelInstance *comp, const char *function, const uint32_t vr[], size_t n,
                       const bool values[]) {
    for (size_t i = 0; i < n; i++)     /* all checked first: the call is all or nothing */
        if (setValue(comp, function, vr[i], values[i] ? 1.0 : 0.0, false, TypeBoolean) != OK)
            return Error;
    for (size_t i = 0; i < n; i++)
        setValue(comp, function, vr[i], values[i] ? 1.0 : 0.0, true, TypeBoolean);
    return OK;
}

Status setFloat64Array(ModelInstance *comp, const char *function, const uint32_t vr[], size_t n,
                       const double values[]) {
    for (size_t i = 0; i < n; i++)     /* all checked first: the call is all or nothing */
        if (setFloat64(comp, function, vr[i], values[i], false) > Warning) return Error;
    Status status = OK;
    for (size_t i = 0; i < n; i++)
        if (setFloat64(comp, function, vr[i], values[i], true) == Warning) status = Warning;
    return status;
}

/* ---- initialisation ---------------------------------------------------------------------- */

Status enterInitializationMode(ModelInstance *comp, double startTime, bool stopTimeDefined,
                               double stopTime) {
    if (!isfinite(startTime)) {
        logMessage(comp, Error, LogError, "start time %g is not finite", startTime);
        return Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        logMessage(comp, Error, LogError, "stop time %g is not after start time %g", stopTime,
                   startTime);
        return Error;
    }
    comp->startTime = startTime;
    comp->stopTimeDefined = stopTimeDefined;
    comp->stopTime = stopTime;
    comp->d.time = startTime;
    comp->d.state = InitializationMode;
    comp->outputsValid = false;
    return OK;
}

/* Warning (logged) when x0(p) is not the static equilibrium the model solves for: for these
 * parameters none was found and the start is only the model's guessed pose. */
static Status checkInitialResidual(ModelInstance *comp) {
    double r = 0;
    if (callCore(comp, MODEL_INITIAL_RESIDUAL, comp->d.p, NULL, NULL, NULL, &r) != 0) {
        logMessage(comp, Error, LogError, "initial state: the model core failed");
        return Error;
    }
    if (r <= MODEL_INITIAL_RESIDUAL_TOLERANCE) return OK;
    logMessage(comp, Warning, LogWarning,
               "initial state: no static equilibrium found for the given parameters (residual "
               "%g > %g); the simulation starts from the model's guessed pose, not at rest",
               r, MODEL_INITIAL_RESIDUAL_TOLERANCE);
    return Warning;
}

/* Error (logged, naming the coordinate) unless the mass matrix at the initial state is positive
 * definite: a negative mass or inertia that each parameter's own range cannot exclude (e.g. a
 * body mass defined as a difference of two parameters). Cholesky factorisation in place. */
static Status checkMassMatrix(ModelInstance *comp) {
#if MODEL_NQ > 0
    double m[MODEL_NQ * MODEL_NQ];   /* column-major, as CasADi writes a dense matrix */
    if (callCore(comp, MODEL_START_MASS_MATRIX, comp->d.p, NULL, NULL, NULL, m) != 0) {
        logMessage(comp, Error, LogError, "initial state: the model core failed");
        return Error;
    }
    for (int j = 0; j < MODEL_NQ; j++) {
        double d = m[j + j * MODEL_NQ];
        for (int k = 0; k < j; k++) d -= m[j + k * MODEL_NQ] * m[j + k * MODEL_NQ];
        if (!(d > 0) || !isfinite(d)) {
            logMessage(comp, Error, LogError,
                       "the mass matrix at the initial state is not positive definite for the "
                       "given parameters (pivot %g at coordinate %s): check the mass and inertia "
                       "parameters for a negative or zero body mass", d,
                       nameOf(StoreState, (size_t)j));
            return Error;
        }
        const double l = sqrt(d);
        m[j + j * MODEL_NQ] = l;
        for (int i = j + 1; i < MODEL_NQ; i++) {
            double v = m[i + j * MODEL_NQ];
            for (int k = 0; k < j; k++) v -= m[i + k * MODEL_NQ] * m[j + k * MODEL_NQ];
            m[i + j * MODEL_NQ] = v / l;
        }
    }
#else
    (void)comp;
#endif
    return OK;
}

/* Error (logged, naming the quantity, its value and the parameters it comes from) unless every
 * derived quantity of the model (PlantModel.derived, e.g. the torso mass total_mass - legs) is
 * above its minimum: a parameter combination no single parameter's range can exclude. */
static Status checkDerived(ModelInstance *comp) {
#if MODEL_N_DERIVED > 0
    double d[MODEL_N_DERIVED];
    if (callCore(comp, MODEL_DERIVED, comp->d.p, NULL, NULL, NULL, d) != 0) {
        logMessage(comp, Error, LogError, "derived parameters: the model core failed");
        return Error;
    }
    for (int k = 0; k < MODEL_N_DERIVED; k++) {
        const DerivedInfo *q = &modelDerived[k];
        const int ok = q->strict ? d[k] > q->min : d[k] >= q->min;
        if (!ok || !isfinite(d[k])) {
            logMessage(comp, Error, LogError,
                       "derived parameter %s = %g %s must be %s %g for the given parameters: %s",
                       q->name, d[k], q->unit, q->strict ? ">" : ">=", q->min, q->description);
            return Error;
        }
    }
#else
    (void)comp;
#endif
    return OK;
}

Status exitInitializationMode(ModelInstance *comp) {
    if (checkDerived(comp) != OK) return Error;
    if (computeInitialState(comp, comp->d.x) != OK) return Error;
    if (checkMassMatrix(comp) != OK) return Error;
    const Status status = checkInitialResidual(comp);
    if (status > Warning) return status;
    comp->d.state = StepMode;
    comp->d.nSubsteps = 0;
    comp->outputsValid = false;
    logMessage(comp, OK, LogEvents, "initialised at t = %g (%d states, sub-step %g s)",
               comp->d.time, NX, comp->d.solver[SOLVER_SUBSTEP]);
    return status;
}

/* ---- snapshots ------------------------------------------------------------------------------- */

#define SNAPSHOT_MAGIC "M03FMUS"   /* 8 bytes with the terminating zero */
#define SNAPSHOT_FORMAT 2u         /* 2: with the CRC-32 of the data */
#define TOKEN_BYTES 64

typedef struct {
    char magic[8];
    uint32_t format;
    uint32_t dataSize;
    uint32_t checksum;             /* CRC-32 (IEEE 802.3) of the InstanceData bytes that follow */
    uint32_t reserved;
    char token[TOKEN_BYTES];
} SnapshotHeader;

/* CRC-32 as zlib computes it (reflected polynomial 0xEDB88320, init and xor-out 0xFFFFFFFF): a
 * flipped bit anywhere in a serialized state is refused rather than simulated. */
static uint32_t crc32(const uint8_t *p, size_t n) {
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc ^= p[i];
        for (int k = 0; k < 8; k++) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
    }
    return crc ^ 0xFFFFFFFFu;
}

InstanceData *snapshotCreate(ModelInstance *comp) {
    InstanceData *s = malloc(sizeof(InstanceData));
    if (!s) {
        logMessage(comp, Error, LogError, "getFMUState: out of memory");
        return NULL;
    }
    memcpy(s, &comp->d, sizeof(InstanceData));
    return s;
}

void snapshotRestore(ModelInstance *comp, const InstanceData *snapshot) {
    memcpy(&comp->d, snapshot, sizeof(InstanceData));
    comp->outputsValid = false;
}

size_t snapshotSerializedSize(void) {
    return sizeof(SnapshotHeader) + sizeof(InstanceData);
}

void snapshotSerialize(const InstanceData *snapshot, uint8_t *buffer) {
    SnapshotHeader h;
    memset(&h, 0, sizeof(h));
    memcpy(h.magic, SNAPSHOT_MAGIC, sizeof(h.magic));
    h.format = SNAPSHOT_FORMAT;
    h.dataSize = (uint32_t)sizeof(InstanceData);
    h.checksum = crc32((const uint8_t *)snapshot, sizeof(InstanceData));
    strncpy(h.token, INSTANTIATION_TOKEN, TOKEN_BYTES - 1);
    memcpy(buffer, &h, sizeof(h));
    memcpy(buffer + sizeof(h), snapshot, sizeof(InstanceData));
}

Status snapshotDeserialize(ModelInstance *comp, const uint8_t *buffer, size_t size,
                           InstanceData **snapshot) {
    SnapshotHeader h;
    if (size != snapshotSerializedSize()) {
        logMessage(comp, Error, LogError,
                   "deserializeFMUState: %zu bytes given, a state of this model has %zu", size,
                   snapshotSerializedSize());
        return Error;
    }
    memcpy(&h, buffer, sizeof(h));
    if (memcmp(h.magic, SNAPSHOT_MAGIC, sizeof(h.magic)) != 0 || h.format != SNAPSHOT_FORMAT) {
        logMessage(comp, Error, LogError,
                   "deserializeFMUState: not a serialized state of this FMU (bad header)");
        return Error;
    }
    h.token[TOKEN_BYTES - 1] = '\0';
    if (strcmp(h.token, INSTANTIATION_TOKEN) != 0 || h.dataSize != sizeof(InstanceData)) {
        logMessage(comp, Error, LogError,
                   "deserializeFMUState: state belongs to model %s, this FMU is %s", h.token,
                   INSTANTIATION_TOKEN);
        return Error;
    }
    if (crc32(buffer + sizeof(h), sizeof(InstanceData)) != h.checksum) {
        logMessage(comp, Error, LogError,
                   "deserializeFMUState: corrupt state (checksum mismatch: the bytes were "
                   "changed after serialization)");
        return Error;
    }
    InstanceData data;
    memcpy(&data, buffer + sizeof(h), sizeof(data));
    const unsigned validStates = Instantiated | InitializationMode | StepMode | StepFailed | Terminated;
    int bad = -1;
    if (!(data.state & validStates) || (data.state & (data.state - 1)) || !isfinite(data.time) ||
        (bad = firstNonFinite(data.x, NX)) >= 0) {
        logMessage(comp, Error, LogError,
                   "deserializeFMUState: corrupt state (%s)",
                   bad >= 0 ? nameOf(StoreState, (size_t)bad) : "life-cycle state or time");
        return Error;
    }
    /* The settable values must pass the same checks as a set call: a serialized state is
     * outside input from a file, and a negative mass must not enter through it. */
    for (size_t vr = 0; vr < N_VARIABLES; vr++) {
        const VariableInfo *v = &modelVariables[vr];
        double value;
        switch (v->storage) {
            case StoreInput:     value = data.u[v->index]; break;
            case StoreParameter: value = data.p[v->index]; break;
            case StoreSolver:    value = data.solver[v->index]; break;
            default: continue;
        }
        if (v->type == TypeBoolean && !(value == 0.0 || value == 1.0)) {
            logMessage(comp, Error, LogError,
                       "deserializeFMUState: corrupt state: the Boolean %s = %.17g is not 0 or 1",
                       v->name, value);
            return Error;
        }
        if (v->variability == Constant && !(value == v->start)) {
            logMessage(comp, Error, LogError,
                       "deserializeFMUState: corrupt state: the constant %s = %.17g differs "
                       "from this FMU's %.17g", v->name, value, v->start);
            return Error;
        }
        if (!isfinite(value) || value < v->min || value > v->max) {
            logMessage(comp, Error, LogError,
                       "deserializeFMUState: corrupt state: %s = %.17g is %s [%g, %g]", v->name,
                       value, isfinite(value) ? "outside its range" : "not finite, range",
                       v->min, v->max);
            return Error;
        }
    }
    InstanceData *s = *snapshot ? *snapshot : malloc(sizeof(InstanceData));
    if (!s) {
        logMessage(comp, Error, LogError, "deserializeFMUState: out of memory");
        return Error;
    }
    memcpy(s, &data, sizeof(data));
    *snapshot = s;
    return OK;
}
