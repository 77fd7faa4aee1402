/*
 * FMI 3.0 Co-Simulation interface: translates the standard's calls into the shared instance and
 * solver functions (model.h). Each function checks the life-cycle state against its mask and its
 * arguments first; every rejected call logs why and returns fmi3Error.
 * Model Exchange, Scheduled Execution, clocks and event mode are not offered: their functions
 * exist (importers load every symbol) and refuse with a message.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"
#include "fmi3Functions.h"

/* Life-cycle states in which each function may be called (FMI 3.0, section 4.2). */
#define MASK_SetDebugLogging          ANY_STATE
#define MASK_EnterInitializationMode  Instantiated
#define MASK_ExitInitializationMode   InitializationMode
#define MASK_Terminate                (StepMode | StepFailed)
#define MASK_Reset                    ANY_STATE
#define MASK_GetFloat64               ANY_STATE   /* FMI 3 allows reading in Instantiated too */
#define MASK_SetFloat64               (Instantiated | InitializationMode | StepMode)
#define MASK_FMUState                 ANY_STATE
#define MASK_DoStep                   StepMode

#define BEGIN(name, mask)                                                    \
    ModelInstance *comp = (ModelInstance *)instance;                         \
    static const char *const FUNCTION = name;                                \
    if (!comp) return fmi3Error;                                             \
    if (checkState(comp, FUNCTION, (mask)) != OK) return fmi3Error

#define REQUIRE_NOT_NULL(arg)                                                \
    do {                                                                     \
        if (checkNotNull(comp, FUNCTION, #arg, (const void *)(arg)) != OK)   \
            return fmi3Error;                                                \
    } while (0)

#define REFUSE(reason)                                                       \
    do {                                                                     \
        logMessage(comp, Error, LogError, "%s: %s", FUNCTION, reason);       \
        return fmi3Error;                                                    \
    } while (0)

static void logSink(ModelInstance *comp, Status status, const char *category,
                    const char *message) {
    fmi3LogMessageCallback logger = (fmi3LogMessageCallback)comp->fmiLogger;
    if (logger) logger(comp->environment, (fmi3Status)status, category, message);
}

/* ---- inquire, logging, life cycle -------------------------------------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    BEGIN("fmi3SetDebugLogging", MASK_SetDebugLogging);
    return (fmi3Status)instanceSetDebugLogging(comp, loggingOn, nCategories, categories);
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible;
    (void)loggingOn;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateModelExchange: this FMU supports Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)intermediateUpdate;
    char text[300];
    if (!instantiationToken || strcmp(instantiationToken, INSTANTIATION_TOKEN) != 0) {
        if (logMessage) {
            snprintf(text, sizeof(text),
                     "fmi3InstantiateCoSimulation: instantiation token %s does not match this "
                     "FMU's %s", instantiationToken ? instantiationToken : "(null)",
                     INSTANTIATION_TOKEN);
            logMessage(instanceEnvironment, fmi3Error, "logStatusError", text);
        }
        return NULL;
    }
    if (eventModeUsed) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: event mode is not supported "
                       "(hasEventMode=false)");
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: intermediate variable access is not "
                       "supported");
        return NULL;
    }
    ModelInstance *comp = instanceCreate(instanceName, instanceEnvironment,
                                         (GenericFunction)logMessage, logSink, loggingOn);
    if (!comp && logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateCoSimulation: out of memory");
    return comp;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName,
                                               fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible;
    (void)loggingOn; (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: this FMU supports Co-Simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    instanceFree((ModelInstance *)instance);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    BEGIN("fmi3EnterInitializationMode", MASK_EnterInitializationMode);
    (void)toleranceDefined;   /* a fixed-step solver: accuracy is set by solver.substep */
    (void)tolerance;
    return (fmi3Status)enterInitializationMode(comp, startTime, stopTimeDefined, stopTime);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    BEGIN("fmi3ExitInitializationMode", MASK_ExitInitializationMode);
    return (fmi3Status)exitInitializationMode(comp);
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    BEGIN("fmi3EnterEventMode", ANY_STATE);
    REFUSE("event mode is not supported (hasEventMode=false)");
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    BEGIN("fmi3Terminate", MASK_Terminate);
    comp->d.state = Terminated;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    BEGIN("fmi3Reset", MASK_Reset);
    instanceReset(comp);
    return fmi3OK;
}

/* ---- values ---------------------------------------------------------------------------------- */

/* Scalar variables only: one value per value reference. */
#define REQUIRE_SCALARS()                                                                    \
    do {                                                                                     \
        if (nValues != nValueReferences) {                                                   \
            logMessage(comp, Error, LogError,                                                \
                       "%s: nValues = %zu but %zu scalar value references were given",       \
                       FUNCTION, nValues, nValueReferences);                                 \
            return fmi3Error;                                                                \
        }                                                                                    \
    } while (0)

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3GetFloat64", MASK_GetFloat64);
    REQUIRE_SCALARS();
    if (nValueReferences == 0) return fmi3OK;
    REQUIRE_NOT_NULL(valueReferences);
    REQUIRE_NOT_NULL(values);
    return (fmi3Status)getFloat64Array(comp, FUNCTION, valueReferences, nValueReferences, values);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3SetFloat64", MASK_SetFloat64);
    REQUIRE_SCALARS();
    if (nValueReferences == 0) return fmi3OK;
    REQUIRE_NOT_NULL(valueReferences);
    REQUIRE_NOT_NULL(values);
    return (fmi3Status)setFloat64Array(comp, FUNCTION, valueReferences, nValueReferences, values);
}

/* Booleans (the motors' enable). */
fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Boolean values[], size_t nValues) {
    BEGIN("fmi3GetBoolean", MASK_GetFloat64);
    REQUIRE_SCALARS();
    if (nValueReferences == 0) return fmi3OK;
    REQUIRE_NOT_NULL(valueReferences);
    REQUIRE_NOT_NULL(values);
    for (size_t i = 0; i < nValueReferences; i++)
        if (getBoolean(comp, FUNCTION, valueReferences[i], &values[i]) != OK) return fmi3Error;
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Boolean values[], size_t nValues) {
    BEGIN("fmi3SetBoolean", MASK_SetFloat64);
    REQUIRE_SCALARS();
    if (nValueReferences == 0) return fmi3OK;
    REQUIRE_NOT_NULL(valueReferences);
    REQUIRE_NOT_NULL(values);
    return (fmi3Status)setBooleanArray(comp, FUNCTION, valueReferences, nValueReferences, values);
}

/* This model has only Float64 and Boolean variables: any value reference of another type is an
 * error. */
#define NO_VARIABLES_OF_TYPE(fn, type, mask, valueType)                                        \
    fmi3Status fn(fmi3Instance instance, const fmi3ValueReference valueReferences[],           \
                  size_t nValueReferences, valueType values[], size_t nValues) {               \
        BEGIN(#fn, mask);                                                                      \
        (void)values; (void)nValues;                                                           \
        if (nValueReferences == 0) return fmi3OK;                                              \
        logMessage(comp, Error, LogError, "%s: this model has no " type " variables (vr %u)",  \
                   FUNCTION, valueReferences ? (unsigned)valueReferences[0] : 0u);             \
        return fmi3Error;                                                                      \
    }

NO_VARIABLES_OF_TYPE(fmi3GetFloat32, "Float32", MASK_GetFloat64, fmi3Float32)
NO_VARIABLES_OF_TYPE(fmi3GetInt8, "Int8", MASK_GetFloat64, fmi3Int8)
NO_VARIABLES_OF_TYPE(fmi3GetUInt8, "UInt8", MASK_GetFloat64, fmi3UInt8)
NO_VARIABLES_OF_TYPE(fmi3GetInt16, "Int16", MASK_GetFloat64, fmi3Int16)
NO_VARIABLES_OF_TYPE(fmi3GetUInt16, "UInt16", MASK_GetFloat64, fmi3UInt16)
NO_VARIABLES_OF_TYPE(fmi3GetInt32, "Int32", MASK_GetFloat64, fmi3Int32)
NO_VARIABLES_OF_TYPE(fmi3GetUInt32, "UInt32", MASK_GetFloat64, fmi3UInt32)
NO_VARIABLES_OF_TYPE(fmi3GetInt64, "Int64", MASK_GetFloat64, fmi3Int64)
NO_VARIABLES_OF_TYPE(fmi3GetUInt64, "UInt64", MASK_GetFloat64, fmi3UInt64)
NO_VARIABLES_OF_TYPE(fmi3GetString, "String", MASK_GetFloat64, fmi3String)
NO_VARIABLES_OF_TYPE(fmi3SetFloat32, "Float32", MASK_SetFloat64, const fmi3Float32)
NO_VARIABLES_OF_TYPE(fmi3SetInt8, "Int8", MASK_SetFloat64, const fmi3Int8)
NO_VARIABLES_OF_TYPE(fmi3SetUInt8, "UInt8", MASK_SetFloat64, const fmi3UInt8)
NO_VARIABLES_OF_TYPE(fmi3SetInt16, "Int16", MASK_SetFloat64, const fmi3Int16)
NO_VARIABLES_OF_TYPE(fmi3SetUInt16, "UInt16", MASK_SetFloat64, const fmi3UInt16)
NO_VARIABLES_OF_TYPE(fmi3SetInt32, "Int32", MASK_SetFloat64, const fmi3Int32)
NO_VARIABLES_OF_TYPE(fmi3SetUInt32, "UInt32", MASK_SetFloat64, const fmi3UInt32)
NO_VARIABLES_OF_TYPE(fmi3SetInt64, "Int64", MASK_SetFloat64, const fmi3Int64)
NO_VARIABLES_OF_TYPE(fmi3SetUInt64, "UInt64", MASK_SetFloat64, const fmi3UInt64)
NO_VARIABLES_OF_TYPE(fmi3SetString, "String", MASK_SetFloat64, const fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                         size_t nValues) {
    BEGIN("fmi3GetBinary", MASK_GetFloat64);
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    REFUSE("this model has no Binary variables");
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    BEGIN("fmi3SetBinary", MASK_SetFloat64);
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    REFUSE("this model has no Binary variables");
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Clock values[]) {
    BEGIN("fmi3GetClock", ANY_STATE);
    (void)valueReferences; (void)values;
    if (nValueReferences == 0) return fmi3OK;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Clock values[]) {
    BEGIN("fmi3SetClock", ANY_STATE);
    (void)valueReferences; (void)values;
    if (nValueReferences == 0) return fmi3OK;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance,
                                               fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    BEGIN("fmi3GetNumberOfVariableDependencies", ANY_STATE);
    (void)valueReference; (void)nDependencies;
    REFUSE("dependencies are given in modelDescription.xml only");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    BEGIN("fmi3GetVariableDependencies", ANY_STATE);
    (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    REFUSE("dependencies are given in modelDescription.xml only");
}

/* ---- FMU state ------------------------------------------------------------------------------- */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3GetFMUState", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUState);
    if (*FMUState) {   /* a state handed back for reuse */
        memcpy(*FMUState, &comp->d, sizeof(InstanceData));
        return fmi3OK;
    }
    InstanceData *s = snapshotCreate(comp);
    if (!s) return fmi3Error;
    *FMUState = s;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    BEGIN("fmi3SetFMUState", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUState);
    snapshotRestore(comp, (const InstanceData *)FMUState);
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3FreeFMUState", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUState);
    free(*FMUState);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    BEGIN("fmi3SerializedFMUStateSize", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUState);
    REQUIRE_NOT_NULL(size);
    *size = snapshotSerializedSize();
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    BEGIN("fmi3SerializeFMUState", MASK_FMUState);
    REQUIRE_NOT_NULL(FMUState);
    REQUIRE_NOT_NULL(serializedState);
    if (size < snapshotSerializedSize()) {
        logMessage(comp, Error, LogError, "%s: buffer of %zu bytes, %zu needed", FUNCTION, size,
                   snapshotSerializedSize());
        return fmi3Error;
    }
    snapshotSerialize((const InstanceData *)FMUState, (uint8_t *)serializedState);
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    BEGIN("fmi3DeserializeFMUState", MASK_FMUState);
    REQUIRE_NOT_NULL(serializedState);
    REQUIRE_NOT_NULL(FMUState);
    InstanceData *s = (InstanceData *)*FMUState;
    if (snapshotDeserialize(comp, (const uint8_t *)serializedState, size, &s) != OK)
        return fmi3Error;
    *FMUState = s;
    return fmi3OK;
}

/* ---- derivatives, configuration, clocks: not offered ----------------------------------------- */

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[],
                                        size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    BEGIN("fmi3GetDirectionalDerivative", ANY_STATE);
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    REFUSE("not provided (providesDirectionalDerivatives=false)");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    BEGIN("fmi3GetAdjointDerivative", ANY_STATE);
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    REFUSE("not provided (providesAdjointDerivatives=false)");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    BEGIN("fmi3EnterConfigurationMode", ANY_STATE);
    REFUSE("this model has no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    BEGIN("fmi3ExitConfigurationMode", ANY_STATE);
    REFUSE("this model has no structural parameters");
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    BEGIN("fmi3GetIntervalDecimal", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)intervals; (void)qualifiers;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    BEGIN("fmi3GetIntervalFraction", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    (void)qualifiers;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    BEGIN("fmi3GetShiftDecimal", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[]) {
    BEGIN("fmi3GetShiftFraction", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    BEGIN("fmi3SetIntervalDecimal", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    BEGIN("fmi3SetIntervalFraction", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    BEGIN("fmi3SetShiftDecimal", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    BEGIN("fmi3SetShiftFraction", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    REFUSE("this model has no clocks");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    BEGIN("fmi3EvaluateDiscreteStates", ANY_STATE);
    REFUSE("this model has no discrete states");
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    BEGIN("fmi3UpdateDiscreteStates", ANY_STATE);
    (void)discreteStatesNeedUpdate; (void)terminateSimulation;
    (void)nominalsOfContinuousStatesChanged; (void)valuesOfContinuousStatesChanged;
    (void)nextEventTimeDefined; (void)nextEventTime;
    REFUSE("event mode is not supported (hasEventMode=false)");
}

/* ---- Model Exchange: not offered -------------------------------------------------------------- */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    BEGIN("fmi3EnterContinuousTimeMode", ANY_STATE);
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    BEGIN("fmi3CompletedIntegratorStep", ANY_STATE);
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    BEGIN("fmi3SetTime", ANY_STATE);
    (void)time;
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    BEGIN("fmi3SetContinuousStates", ANY_STATE);
    (void)continuousStates; (void)nContinuousStates;
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    BEGIN("fmi3GetContinuousStateDerivatives", ANY_STATE);
    (void)derivatives; (void)nContinuousStates;
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators) {
    BEGIN("fmi3GetEventIndicators", ANY_STATE);
    (void)eventIndicators; (void)nEventIndicators;
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    BEGIN("fmi3GetContinuousStates", ANY_STATE);
    (void)continuousStates; (void)nContinuousStates;
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    BEGIN("fmi3GetNominalsOfContinuousStates", ANY_STATE);
    (void)nominals; (void)nContinuousStates;
    REFUSE("this FMU supports Co-Simulation only");
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    BEGIN("fmi3GetNumberOfEventIndicators", ANY_STATE);
    REQUIRE_NOT_NULL(nEventIndicators);
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    BEGIN("fmi3GetNumberOfContinuousStates", ANY_STATE);
    REQUIRE_NOT_NULL(nContinuousStates);
    *nContinuousStates = 0;   /* Co-Simulation: the states are internal */
    return fmi3OK;
}

/* ---- Co-Simulation ------------------------------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    BEGIN("fmi3EnterStepMode", ANY_STATE);
    REFUSE("event mode is not supported, so Step Mode is never left");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3GetOutputDerivatives", ANY_STATE);
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    REFUSE("not provided (maxOutputDerivativeOrder=0)");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    BEGIN("fmi3DoStep", MASK_DoStep);
    (void)noSetFMUStatePriorToCurrentPoint;
    REQUIRE_NOT_NULL(eventHandlingNeeded);
    REQUIRE_NOT_NULL(terminateSimulation);
    REQUIRE_NOT_NULL(earlyReturn);
    REQUIRE_NOT_NULL(lastSuccessfulTime);
    const Status status = doStep(comp, FUNCTION, currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = comp->d.time;
    return (fmi3Status)status;
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    BEGIN("fmi3ActivateModelPartition", ANY_STATE);
    (void)clockReference; (void)activationTime;
    REFUSE("this FMU supports Co-Simulation only");
}
