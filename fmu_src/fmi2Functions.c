/*
 * FMI 2.0 Co-Simulation interface: translates the standard's calls into the shared instance and
 * solver functions (model.h). Each function checks the life-cycle state against its mask and its
 * arguments before doing anything; every rejected call logs why and returns fmi2Error.
 * Model Exchange is not offered: its functions exist (importers load every symbol) and refuse.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"
#include "fmi2Functions.h"

/* Life-cycle states in which each function may be called (FMI 2.0, section 4.2.4). */
#define MASK_SetDebugLogging          ANY_STATE
#define MASK_SetupExperiment          Instantiated
#define MASK_EnterInitializationMode  Instantiated
#define MASK_ExitInitializationMode   InitializationMode
#define MASK_Terminate                (StepMode | StepFailed)
#define MASK_Reset                    ANY_STATE
#define MASK_GetReal                  (InitializationMode | StepMode | StepFailed | Terminated)
#define MASK_SetReal                  (Instantiated | InitializationMode | StepMode)
#define MASK_FMUState                 ANY_STATE
#define MASK_DoStep                   StepMode
#define MASK_GetStatus                (StepMode | StepFailed | Terminated)

#define BEGIN(name, mask)                                                    \
    ModelInstance *comp = (ModelInstance *)c;                                \
    static const char *const FUNCTION = name;                                \
    if (!comp) return fmi2Error;                                             \
    if (checkState(comp, FUNCTION, (mask)) != OK) return fmi2Error

#define REQUIRE_NOT_NULL(arg)                                                \
    do {                                                                     \
        if (checkNotNull(comp, FUNCTION, #arg, (const void *)(arg)) != OK)   \
            return fmi2Error;                                                \
    } while (0)

/* The FMI 2 logger takes a printf format: pass the finished text with '%' escaped. */
static void logSink(ModelInstance *comp, Status status, const char *category,
                    const char *message) {
    fmi2CallbackLogger logger = (fmi2CallbackLogger)comp->fmiLogger;
    if (!logger) return;
    char escaped[2048];
    size_t j = 0;
    for (size_t i = 0; message[i] && j + 2 < sizeof(escaped); i++) {
        if (message[i] == '%') escaped[j++] = '%';
        escaped[j++] = message[i];
    }
    escaped[j] = '\0';
    logger(comp->environment, comp->instanceName, (fmi2Status)status, category, escaped);
}

/* ---- inquire, logging, life cycle -------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    BEGIN("fmi2SetDebugLogging", MASK_SetDebugLogging);
    return (fmi2Status)instanceSetDebugLogging(comp, loggingOn != fmi2False, nCategories,
                                               categories);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation;
    (void)visible;
    fmi2CallbackLogger logger = functions ? functions->logger : NULL;
    void *env = functions ? functions->componentEnvironment : NULL;
    const char *name = instanceName ? instanceName : "";
    if (fmuType != fmi2CoSimulation) {
        if (logger)
            logger(env, name, fmi2Error, "logStatusError",
                   "fmi2Instantiate: this FMU supports Co-Simulation only");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        if (logger)
            logger(env, name, fmi2Error, "logStatusError",
                   "fmi2Instantiate: GUID %s does not match this FMU's %s",
                   fmuGUID ? fmuGUID : "(null)", INSTANTIATION_TOKEN);
        return NULL;
    }
    ModelInstance *comp =
        instanceCreate(name, env, (GenericFunction)logger, logSink, loggingOn != fmi2False);
    if (!comp && logger) logger(env, name, fmi2Error, "logStatusError", "fmi2Instantiate: out of memory");
    return comp;
}

void fmi2FreeInstance(fmi2Component c) {
    instanceFree((ModelInstance *)c);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined,
                               fmi2Real stopTime) {
    BEGIN("fmi2SetupExperiment", MASK_SetupExperiment);
    (void)toleranceDefined;   /* a fixed-step solver: accuracy is set by solver.substep */
    (void)tolerance;
    /* Recorded now, applied by enterInitializationMode (which is where FMI 3 passes them). */
    comp->startTime = startTime;
    comp->stopTimeDefined = stopTimeDefined != fmi2False;
    comp->stopTime = stopTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN("fmi2EnterInitializationMode", MASK_EnterInitializationMode);
    return (fmi2Status)enterInitializationMode(comp, comp->startTime, comp->stopTimeDefined,
                                               comp->stopTime);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    BEGIN("fmi2ExitInitializationMode", MASK_ExitInitializationMode);
    return (fmi2Status)exitInitializationMode(comp);
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN("fmi2Terminate", MASK_Terminate);
    comp->d.state = Terminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN("fmi2Reset", MASK_Reset);
    instanceReset(comp);
    return fmi2OK;
}

/* ---- values ---------------------------------------------------------------------------------- */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    BEGIN("fmi2GetReal", MASK_GetReal);
    if (nvr == 0) return fmi2OK;
    REQUIRE_NOT_NULL(vr);
    REQUIRE_NOT_NULL(value);
    return (fmi2Status)getFloat64Array(comp, FUNCTION, vr, nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    BEGIN("fmi2SetReal", MASK_SetReal);
    if (nvr == 0) return fmi2OK;
    REQUIRE_NOT_NULL(vr);
    REQUIRE_NOT_NULL(value);
    return (fmi2Status)setFloat64Array(comp, FUNCTION, vr, nvr, value);
}

/* This model has only Real and Boolean variables: any value reference of another type is an
 * error. */
#define NO_VARIABLES_OF_TYPE(fn, type, mask, valueType)                                        \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, valueType value[]) { \
        BEGIN(#fn, mask);                                                                      \
        (void)value;                                                                           \
        if (nvr == 0) return fmi2OK;                                                           \
        logMessage(comp, Error, LogError, "%s: this model has no " type " variables (vr %u)",  \
                   FUNCTION, vr ? (unsigned)vr[0] : 0u);                                       \
        return fmi2Error;                                                                      \
    }

NO_VARIABLES_OF_TYPE(fmi2GetInteger, "Integer", MASK_GetReal, fmi2Integer)
NO_VARIABLES_OF_TYPE(fmi2GetString, "String", MASK_GetReal, fmi2String)
NO_VARIABLES_OF_TYPE(fmi2SetInteger, "Integer", MASK_SetReal, const fmi2Integer)

/* Booleans (the motors' enable): fmi2Boolean is an int, any non-zero value is true. */
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    BEGIN("fmi2GetBoolean", MASK_GetReal);
    if (nvr == 0) return fmi2OK;
    REQUIRE_NOT_NULL(vr);
    REQUIRE_NOT_NULL(value);
    for (size_t i = 0; i < nvr; i++) {
        bool b = false;
        if (getBoolean(comp, FUNCTION, vr[i], &b) != OK) return fmi2Error;
        value[i] = b ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

/* At most this many values per call (the values are converted into a local array first). */
#define MAX_BOOLEANS_PER_CALL 256

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    BEGIN("fmi2SetBoolean", MASK_SetReal);
    if (nvr == 0) return fmi2OK;
    REQUIRE_NOT_NULL(vr);
    REQUIRE_NOT_NULL(value);
    if (nvr > MAX_BOOLEANS_PER_CALL) {
        logMessage(comp, Error, LogError, "%s: %zu values in one call (at most %d)", FUNCTION,
                   nvr, MAX_BOOLEANS_PER_CALL);
        return fmi2Error;
    }
    bool b[MAX_BOOLEANS_PER_CALL];
    for (size_t i = 0; i < nvr; i++) b[i] = value[i] != fmi2False;
    return (fmi2Status)setBooleanArray(comp, FUNCTION, vr, nvr, b);
}
NO_VARIABLES_OF_TYPE(fmi2SetString, "String", MASK_SetReal, const fmi2String)

/* ---- FMU state ------------------------------------------------------------------------------- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2GetFMUstate", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUstate);
    if (*FMUstate) {   /* a state handed back for reuse */
        memcpy(*FMUstate, &comp->d, sizeof(InstanceData));
        return fmi2OK;
    }
    InstanceData *s = snapshotCreate(comp);
    if (!s) return fmi2Error;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN("fmi2SetFMUstate", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUstate);
    snapshotRestore(comp, (const InstanceData *)FMUstate);
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2FreeFMUstate", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUstate);
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN("fmi2SerializedFMUstateSize", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUstate);
    REQUIRE_NOT_NULL(size);
    *size = snapshotSerializedSize();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size) {
    BEGIN("fmi2SerializeFMUstate", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUstate);
    REQUIRE_NOT_NULL(serializedState);
    if (size < snapshotSerializedSize()) {
        logMessage(comp, Error, LogError, "%s: buffer of %zu bytes, %zu needed", FUNCTION, size,
                   snapshotSerializedSize());
        return fmi2Error;
    }
    snapshotSerialize((const InstanceData *)FMUstate, (uint8_t *)serializedState);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN("fmi2DeSerializeFMUstate", MASK_FMUState);
    REQUIRE_NOT_NULL(serializedState);
    REQUIRE_NOT_NULL(FMUstate);
    InstanceData *s = (InstanceData *)*FMUstate;
    if (snapshotDeserialize(comp, (const uint8_t *)serializedState, size, &s) != OK)
        return fmi2Error;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    BEGIN("fmi2GetDirectionalDerivative", ANY_STATE);
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown;
    (void)dvUnknown;
    logMessage(comp, Error, LogError, "%s: not provided (providesDirectionalDerivative=false)",
               FUNCTION);
    return fmi2Error;
}

/* ---- Co-Simulation ------------------------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    BEGIN("fmi2SetRealInputDerivatives", ANY_STATE);
    (void)vr; (void)nvr; (void)order; (void)value;
    logMessage(comp, Error, LogError, "%s: inputs are held constant (canInterpolateInputs=false)",
               FUNCTION);
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    BEGIN("fmi2GetRealOutputDerivatives", ANY_STATE);
    (void)vr; (void)nvr; (void)order; (void)value;
    logMessage(comp, Error, LogError, "%s: not provided (maxOutputDerivativeOrder=0)", FUNCTION);
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN("fmi2DoStep", MASK_DoStep);
    (void)noSetFMUStatePriorToCurrentPoint;
    return (fmi2Status)doStep(comp, FUNCTION, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    BEGIN("fmi2CancelStep", ANY_STATE);
    logMessage(comp, Error, LogError, "%s: steps are synchronous (canRunAsynchronuously=false)",
               FUNCTION);
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    BEGIN("fmi2GetStatus", MASK_GetStatus);
    (void)s; (void)value;
    logMessage(comp, Discard, LogError, "%s: no asynchronous step status (steps are synchronous)",
               FUNCTION);
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN("fmi2GetRealStatus", MASK_GetStatus);
    REQUIRE_NOT_NULL(value);
    if (s != fmi2LastSuccessfulTime) {
        logMessage(comp, Discard, LogError, "%s: only fmi2LastSuccessfulTime is a Real status",
                   FUNCTION);
        return fmi2Discard;
    }
    *value = comp->d.time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN("fmi2GetIntegerStatus", MASK_GetStatus);
    (void)s; (void)value;
    logMessage(comp, Discard, LogError, "%s: there is no Integer status", FUNCTION);
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN("fmi2GetBooleanStatus", MASK_GetStatus);
    REQUIRE_NOT_NULL(value);
    if (s != fmi2Terminated) {
        logMessage(comp, Discard, LogError, "%s: only fmi2Terminated is a Boolean status",
                   FUNCTION);
        return fmi2Discard;
    }
    *value = fmi2False;   /* the plant never asks to stop the simulation */
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    BEGIN("fmi2GetStringStatus", MASK_GetStatus);
    (void)s; (void)value;
    logMessage(comp, Discard, LogError, "%s: there is no String status", FUNCTION);
    return fmi2Discard;
}

/* ---- Model Exchange: not offered -------------------------------------------------------------- */

#define NOT_MODEL_EXCHANGE(fn)                                                           \
    logMessage((ModelInstance *)c, Error, LogError,                                      \
               fn ": this FMU supports Co-Simulation only");                             \
    return fmi2Error

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2EnterEventMode");
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    (void)eventInfo;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2NewDiscreteStates");
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2EnterContinuousTimeMode");
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2CompletedIntegratorStep");
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2SetTime");
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2SetContinuousStates");
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives; (void)nx;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2GetDerivatives");
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators; (void)ni;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2GetEventIndicators");
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2GetContinuousStates");
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal; (void)nx;
    if (!c) return fmi2Error;
    NOT_MODEL_EXCHANGE("fmi2GetNominalsOfContinuousStates");
}
