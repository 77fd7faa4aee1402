/*
 * The model interface: the one contract between the shared FMI glue (fmi2Functions.c,
 * fmi3Functions.c, instance.c, cosimulation.c) and a generated model core.
 *
 * A model is only generated files, the glue never changes per model:
 *   config.h            identifier, instantiation token, sizes, names of the core functions
 *   model_variables.c   the variable table (name, storage, variability, start, min, max), indexed by
 *                       value reference
 *   <id>_core.c/.h      the CasADi-generated step, output, initial-state and initial-residual
 *                       functions
 * The glue is FMI-version agnostic except for fmi2Functions.c / fmi3Functions.c, which translate
 * the two standards' calls into the functions declared here.
 *
 * Every value is stored as a 64-bit float: plant signals, parameters and the solver's own
 * parameter are FMI 2 Real / FMI 3 Float64; a motor's enable is an FMI Boolean held as 0 or 1.
 */
#ifndef M03_MODEL_H
#define M03_MODEL_H

#include <stddef.h>
#include <stdbool.h>
#include <stdint.h>

#include "config.h"

/* Every external symbol of the glue that is not an FMI function carries the model's identifier
 * (m03_glue_doStep, ...): a binary built from these sources without -fvisibility=hidden (fmpy's
 * CMake project, another tool's build) then exports nothing a host could mistake for its own —
 * a host defining its own doStep used to get fmi2DoStep = OK while this FMU never advanced. The
 * FMI functions keep their standard names; the generated core's symbols carry the identifier
 * already. */
#define GLUE_CAT_(id, name) id##_glue_##name
#define GLUE_CAT(id, name) GLUE_CAT_(id, name)
#define GLUE(name) GLUE_CAT(MODEL_IDENTIFIER, name)
#define instanceCreate          GLUE(instanceCreate)
#define instanceFree            GLUE(instanceFree)
#define instanceReset           GLUE(instanceReset)
#define instanceSetDebugLogging GLUE(instanceSetDebugLogging)
#define logMessage              GLUE(logMessage)
#define checkState              GLUE(checkState)
#define checkNotNull            GLUE(checkNotNull)
#define getFloat64Array         GLUE(getFloat64Array)
#define setFloat64              GLUE(setFloat64)
#define setFloat64Array         GLUE(setFloat64Array)
#define getBoolean              GLUE(getBoolean)
#define setBooleanArray         GLUE(setBooleanArray)
#define enterInitializationMode GLUE(enterInitializationMode)
#define exitInitializationMode  GLUE(exitInitializationMode)
#define snapshotCreate          GLUE(snapshotCreate)
#define snapshotRestore         GLUE(snapshotRestore)
#define snapshotSerializedSize  GLUE(snapshotSerializedSize)
#define snapshotSerialize       GLUE(snapshotSerialize)
#define snapshotDeserialize     GLUE(snapshotDeserialize)
#define modelStep               GLUE(modelStep)
#define firstNonFinite          GLUE(firstNonFinite)
#define nameOf                  GLUE(nameOf)
#define doStep                  GLUE(doStep)
#define modelVariables          GLUE(modelVariables)
#define modelDerived            GLUE(modelDerived)

/* A fixed-size array must have at least one element in ISO C. */
#define ARRAY_LEN(n) ((n) > 0 ? (n) : 1)

#define xstr(s) str(s)
#define str(s) #s

/* Status codes: numerically equal to fmi2Status and fmi3Status. */
typedef enum { OK = 0, Warning = 1, Discard = 2, Error = 3, Fatal = 4 } Status;

/* Life-cycle states, one bit each so that each FMI function can declare the states it accepts. */
typedef enum {
    Instantiated       = 1 << 0,
    InitializationMode = 1 << 1,
    StepMode           = 1 << 2,  /* FMI 2 "stepComplete", FMI 3 "Step Mode" */
    StepFailed         = 1 << 3,  /* a step diverged: state rolled back, only inspection and recovery */
    Terminated         = 1 << 4
} ModelState;

#define ANY_STATE (Instantiated | InitializationMode | StepMode | StepFailed | Terminated)

/* Where a variable's value lives. */
typedef enum {
    StoreTime,       /* the independent variable */
    StoreInput,      /* u[index] */
    StoreParameter,  /* p[index] */
    StoreSolver,     /* solver parameters owned by the glue; index SOLVER_SUBSTEP */
    StoreOutput,     /* y[index], computed from (x, u, p) */
    StoreState       /* x[index], read-only */
} Storage;

/* Constant: a value the model was built with (e.g. the MIT protocol ranges, which are the
 * inputs' min/max); never settable. */
typedef enum { Continuous, Fixed, Tunable, Constant } Variability;

enum { SOLVER_SUBSTEP = 0, N_SOLVER_PARAMETERS };

/* The FMI type of a variable. A Boolean (a motor's enable) is stored like any input as a
 * double, 0 or 1, and read and written only through the Boolean functions. */
typedef enum { TypeFloat64, TypeBoolean } VariableType;

typedef struct {
    const char *name;
    Storage storage;
    Variability variability;
    size_t index;
    double start;
    double min;   /* -INFINITY when unbounded */
    double max;   /* +INFINITY when unbounded */
    VariableType type;
} VariableInfo;

/* Indexed by value reference; generated (model_variables.c). */
extern const VariableInfo modelVariables[N_VARIABLES];

/* A physical quantity derived from several parameters (e.g. torso mass = total - legs) that
 * must be > min (strict) or >= min; checked at exitInitializationMode. Generated. */
typedef struct {
    const char *name;
    const char *unit;
    const char *description;   /* what it is and from which parameters */
    double min;
    int strict;
} DerivedInfo;

extern const DerivedInfo modelDerived[MODEL_N_DERIVED > 0 ? MODEL_N_DERIVED : 1];

/* Log categories (the names are listed in both modelDescription.xml files). */
typedef enum {
    LogEvents  = 1 << 0,   /* "logEvents": life cycle and parameter changes */
    LogWarning = 1 << 1,   /* "logStatusWarning" */
    LogError   = 1 << 2    /* "logStatusError": always delivered */
} LogCategory;

struct ModelInstance;

/* Any function pointer (ISO C converts between function pointer types, not to void *). */
typedef void (*GenericFunction)(void);

/* Delivers one formatted message to the importer's logger (set by the FMI 2 / FMI 3 layer). */
typedef void (*LogSink)(struct ModelInstance *comp, Status status, const char *category,
                        const char *message);

/* Everything an FMU state snapshot holds: the instance's mutable data, nothing else. */
typedef struct {
    ModelState state;
    double time;
    double x[ARRAY_LEN(NX)];
    double u[ARRAY_LEN(NU)];
    double p[ARRAY_LEN(NP)];
    double solver[N_SOLVER_PARAMETERS];
    uint64_t nSubsteps;       /* internal steps taken since initialisation */
} InstanceData;

typedef struct ModelInstance {
    InstanceData d;

    char *instanceName;
    void *environment;          /* the importer's componentEnvironment / instanceEnvironment */
    GenericFunction fmiLogger;  /* the FMI 2 or FMI 3 logger; the version's sink casts it back */
    LogSink logSink;
    unsigned logCategories;     /* enabled categories; LogError is delivered regardless */

    double startTime;
    bool stopTimeDefined;
    double stopTime;

    bool outputsValid;          /* y matches (x, u, p) */
    double y[ARRAY_LEN(NY)];

    /* CasADi work memory, sized for the largest of the core functions. */
    const casadi_real *arg[MODEL_SZ_ARG];   /* >= 4 */
    casadi_real *res[MODEL_SZ_RES];
    casadi_int iw[ARRAY_LEN(MODEL_SZ_IW)];
    casadi_real w[ARRAY_LEN(MODEL_SZ_W)];
} ModelInstance;

/* ---- instance.c: life cycle, values, snapshots, logging -------------------------------- */

ModelInstance *instanceCreate(const char *instanceName, void *environment,
                              GenericFunction fmiLogger, LogSink sink, bool loggingOn);
void instanceFree(ModelInstance *comp);
/* Back to the freshly instantiated state with start values. */
void instanceReset(ModelInstance *comp);

void logMessage(ModelInstance *comp, Status status, LogCategory category, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 4, 5)))
#endif
    ;
/* Enables categories by name; NULL or empty list with loggingOn enables all. Error on unknown. */
Status instanceSetDebugLogging(ModelInstance *comp, bool loggingOn, size_t nCategories,
                               const char *const categories[]);

/* Error (logged, naming function and state) unless comp->d.state is in mask. */
Status checkState(ModelInstance *comp, const char *function, unsigned mask);
/* Error (logged) if p is NULL. */
Status checkNotNull(ModelInstance *comp, const char *function, const char *argument,
                    const void *p);

/* The n values of vr[] into values[]; Error (logged) at the first value reference that is not
 * a Float64 variable's (the values before it read), or when the start state or the outputs
 * cannot be computed; the worst status of the reads otherwise (Warning: an output is not
 * finite). */
Status getFloat64Array(ModelInstance *comp, const char *function, const uint32_t vr[], size_t n,
                       double values[]);
/* Validates the value reference, the life-cycle state against the variable's causality and
 * variability, finiteness and [min, max]; the value is stored only if all checks pass and
 * apply is true (apply = false only checks). */
Status setFloat64(ModelInstance *comp, const char *function, uint32_t vr, double value,
                  bool apply);
/* Sets n values atomically: all are checked first, none is applied if one is rejected. */
Status setFloat64Array(ModelInstance *comp, const char *function, const uint32_t vr[], size_t n,
                       const double values[]);
/* The same for Boolean variables (Error naming the variable for a value reference of another
 * type, and Float64 access to a Boolean is an Error too). */
Status getBoolean(ModelInstance *comp, const char *function, uint32_t vr, bool *value);
Status setBooleanArray(ModelInstance *comp, const char *function, const uint32_t vr[], size_t n,
                       const bool values[]);

Status enterInitializationMode(ModelInstance *comp, double startTime, bool stopTimeDefined,
                               double stopTime);
/* Computes the consistent initial state x0(p) and enters Step Mode. Error (logged) when the
 * mass matrix at x0 is not positive definite (MODEL_NQ > 0); Warning (logged) when x0 is not at
 * the model's static equilibrium (initial residual above its tolerance). */
Status exitInitializationMode(ModelInstance *comp);

/* Snapshots (FMI "FMU state"). */
InstanceData *snapshotCreate(ModelInstance *comp);
void snapshotRestore(ModelInstance *comp, const InstanceData *snapshot);
size_t snapshotSerializedSize(void);
void snapshotSerialize(const InstanceData *snapshot, uint8_t *buffer);
/* Validates format, model token and size; Error (logged) naming the mismatch. */
Status snapshotDeserialize(ModelInstance *comp, const uint8_t *buffer, size_t size,
                           InstanceData **snapshot);

/* One step of the generated integrator from x over h with the current u and p; 0 on success. */
int modelStep(ModelInstance *comp, const double *x, double h, double *xNext);
/* Index of the first non-finite entry of v[0..n), or -1. */
int firstNonFinite(const double *v, size_t n);
/* Name of the variable stored at (storage, index), for messages. */
const char *nameOf(Storage storage, size_t index);

/* ---- cosimulation.c: the fixed-step solver --------------------------------------------- */

/* Advances from currentTime by h with ceil(h / solver.substep) equal sub-steps of the generated
 * step function. On a bad argument nothing changes; on divergence (a non-finite state) the
 * state is rolled back to currentTime and the instance enters StepFailed. */
Status doStep(ModelInstance *comp, const char *function, double currentTime, double h);

/* The largest number of sub-steps one doStep may take; more means an absurd step size. */
#define MAX_SUBSTEPS_PER_DOSTEP 10000000ULL

#endif /* M03_MODEL_H */
