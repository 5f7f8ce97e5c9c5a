/*
 * FMI 3.0 co-simulation boilerplate shared by every FMI 3.0 model in fmu_build:
 * the call-order state machine, get/set of Float64 by value reference, logging
 * through the logMessage callback. The model tables, start values and the RK4
 * integrator come from engine.h, shared with the FMI 2.0 layer. Nothing here is
 * model specific: a model supplies the generated variables.h and
 * model_derivatives() (see model.h).
 *
 * Every fmi3Error is logged (whatever loggingOn says, so that an importer always
 * learns why) and leaves the instance in the error state, from which only
 * getters, fmi3Reset and fmi3FreeInstance are accepted. Model exchange,
 * scheduled execution, event mode, clocks and FMU states are not offered.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "engine.h"
#include "fmi3Functions.h"

/* The independent variable follows the table's variables (fmu_build/_codegen.py). */
#define VR_TIME NUM_REALS

/* Must match LOG_CATEGORIES in fmu_build/_codegen.py (modelDescription.xml). */
static const char *const log_categories[] = {"logStatusError", "logStatusDiscard", "logCalls"};
#define NUM_LOG_CATEGORIES (sizeof log_categories / sizeof log_categories[0])

typedef enum {
    INSTANTIATED = 1 << 0,
    INITIALIZATION_MODE = 1 << 1,
    STEP_MODE = 1 << 2,
    STEP_FAILED = 1 << 3, /* a step was discarded; the importer must terminate or reset */
    TERMINATED = 1 << 4,
    ERROR_STATE = 1 << 5
} ModelState;

/* Allowed states per function, from the co-simulation state machine of FMI 3.0 (4.2). */
#define ANY_STATE (INSTANTIATED | INITIALIZATION_MODE | STEP_MODE | STEP_FAILED | TERMINATED | ERROR_STATE)
#define MASK_ENTER_INITIALIZATION INSTANTIATED
#define MASK_EXIT_INITIALIZATION INITIALIZATION_MODE
#define MASK_TERMINATE (STEP_MODE | STEP_FAILED)
#define MASK_GET (INITIALIZATION_MODE | STEP_MODE | STEP_FAILED | TERMINATED | ERROR_STATE)
#define MASK_SET (INSTANTIATED | INITIALIZATION_MODE | STEP_MODE)
#define MASK_SET_PARAMETER (INSTANTIATED | INITIALIZATION_MODE)
#define MASK_DO_STEP STEP_MODE

#define LOG_BUFFER_SIZE 1024

typedef struct {
    fmi3InstanceEnvironment environment;
    fmi3LogMessageCallback log_message;
    char *instance_name;
    int log_calls;
    ModelState state;
    double start_time;
    double time; /* end of the last completed step: currentCommunicationPoint + h */
    double value[NUM_REALS];
} Instance;

static const char *state_name(ModelState state)
{
    switch (state) {
    case INSTANTIATED: return "instantiated";
    case INITIALIZATION_MODE: return "initializationMode";
    case STEP_MODE: return "stepMode";
    case STEP_FAILED: return "stepFailed";
    case TERMINATED: return "terminated";
    case ERROR_STATE: return "error";
    }
    return "unknown";
}

/* FMI 3.0 has no instance name in the callback: prefix it, as importers print the message. */
static void vlog(fmi3LogMessageCallback log_message, fmi3InstanceEnvironment environment, const char *instance_name,
                 fmi3Status status, const char *category, const char *format, va_list args)
{
    char text[LOG_BUFFER_SIZE];
    char message[LOG_BUFFER_SIZE + 64];
    if (log_message == NULL) return;
    vsnprintf(text, sizeof text, format, args);
    snprintf(message, sizeof message, "%s: %s", instance_name, text);
    log_message(environment, status, category, message);
}

static void log_to(fmi3LogMessageCallback log_message, fmi3InstanceEnvironment environment,
                   const char *instance_name, fmi3Status status, const char *category, const char *format, ...)
{
    va_list args;
    va_start(args, format);
    vlog(log_message, environment, instance_name, status, category, format, args);
    va_end(args);
}

/* Logs the error, moves the instance to the error state and returns fmi3Error. */
static fmi3Status fail(Instance *inst, const char *format, ...)
{
    va_list args;
    va_start(args, format);
    vlog(inst->log_message, inst->environment, inst->instance_name, fmi3Error, "logStatusError", format, args);
    va_end(args);
    inst->state = ERROR_STATE;
    return fmi3Error;
}

/* The common entry of every function taking an instance: NULL when the call must
 * be refused (NULL instance, or a state the function is not allowed in). */
static Instance *enter(fmi3Instance instance, const char *function, unsigned allowed)
{
    Instance *inst = (Instance *)instance;
    if (inst == NULL) return NULL;
    if (!(inst->state & allowed)) {
        fail(inst, "%s: not allowed in state %s", function, state_name(inst->state));
        return NULL;
    }
    if (inst->log_calls)
        log_to(inst->log_message, inst->environment, inst->instance_name, fmi3OK, "logCalls", "%s", function);
    return inst;
}

static void reset_instance(Instance *inst)
{
    load_start_values(inst->value);
    inst->start_time = 0.0;
    inst->time = 0.0;
    inst->state = INSTANTIATED;
}

/* ---------------------------------------------------------------- common functions */

FMI3_Export const char *fmi3GetVersion(void) { return fmi3Version; }

FMI3_Export fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                                           const fmi3String categories[])
{
    Instance *inst = enter(instance, "fmi3SetDebugLogging", ANY_STATE);
    size_t i, j;
    int log_calls = 0;
    if (inst == NULL) return fmi3Error;
    if (nCategories > 0 && categories == NULL) return fail(inst, "fmi3SetDebugLogging: categories is NULL");
    for (i = 0; i < nCategories; i++) {
        for (j = 0; j < NUM_LOG_CATEGORIES; j++)
            if (categories[i] != NULL && strcmp(categories[i], log_categories[j]) == 0) break;
        if (j == NUM_LOG_CATEGORIES)
            return fail(inst, "fmi3SetDebugLogging: unknown log category %s",
                        categories[i] != NULL ? categories[i] : "(NULL)");
        if (strcmp(log_categories[j], "logCalls") == 0) log_calls = 1;
    }
    /* Errors and discards are always reported; only the call trace is switchable. */
    inst->log_calls = loggingOn && (nCategories == 0 || log_calls);
    return fmi3OK;
}

FMI3_Export fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                                      fmi3String resourcePath, fmi3Boolean visible,
                                                      fmi3Boolean loggingOn,
                                                      fmi3InstanceEnvironment instanceEnvironment,
                                                      fmi3LogMessageCallback logMessage)
{
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    log_to(logMessage, instanceEnvironment, instanceName != NULL ? instanceName : "(NULL)", fmi3Error,
           "logStatusError", "fmi3InstantiateModelExchange: %s supports co-simulation only", MODEL_IDENTIFIER);
    return NULL;
}

FMI3_Export fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
    const fmi3ValueReference requiredIntermediateVariables[], size_t nRequiredIntermediateVariables,
    fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
    fmi3IntermediateUpdateCallback intermediateUpdate)
{
    const char *name = instanceName != NULL ? instanceName : "(NULL)";
    Instance *inst;
    (void)resourcePath; /* the model needs no resources */
    (void)visible;
    (void)earlyReturnAllowed; /* a step never returns early */
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate; /* providesIntermediateUpdate is false */
    if (instanceName == NULL || instanceName[0] == '\0') {
        log_to(logMessage, instanceEnvironment, name, fmi3Error, "logStatusError",
               "fmi3InstantiateCoSimulation: instanceName is empty");
        return NULL;
    }
    if (eventModeUsed) {
        log_to(logMessage, instanceEnvironment, name, fmi3Error, "logStatusError",
               "fmi3InstantiateCoSimulation: %s has no event mode (hasEventMode is false)", MODEL_IDENTIFIER);
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        log_to(logMessage, instanceEnvironment, name, fmi3Error, "logStatusError",
               "fmi3InstantiateCoSimulation: %s provides no intermediate variables", MODEL_IDENTIFIER);
        return NULL;
    }
    if (instantiationToken == NULL || strcmp(instantiationToken, INSTANTIATION_TOKEN) != 0) {
        log_to(logMessage, instanceEnvironment, name, fmi3Error, "logStatusError",
               "fmi3InstantiateCoSimulation: instantiationToken %s does not match this binary's %s",
               instantiationToken != NULL ? instantiationToken : "(NULL)", INSTANTIATION_TOKEN);
        return NULL;
    }
    inst = (Instance *)calloc(1, sizeof(Instance));
    if (inst == NULL) return NULL;
    inst->instance_name = (char *)malloc(strlen(instanceName) + 1);
    if (inst->instance_name == NULL) {
        free(inst);
        return NULL;
    }
    strcpy(inst->instance_name, instanceName);
    inst->environment = instanceEnvironment;
    inst->log_message = logMessage;
    inst->log_calls = loggingOn != fmi3False;
    reset_instance(inst);
    return inst;
}

FMI3_Export fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
    fmi3ClockUpdateCallback clockUpdate, fmi3LockPreemptionCallback lockPreemption,
    fmi3UnlockPreemptionCallback unlockPreemption)
{
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    log_to(logMessage, instanceEnvironment, instanceName != NULL ? instanceName : "(NULL)", fmi3Error,
           "logStatusError", "fmi3InstantiateScheduledExecution: %s supports co-simulation only",
           MODEL_IDENTIFIER);
    return NULL;
}

FMI3_Export void fmi3FreeInstance(fmi3Instance instance)
{
    Instance *inst = enter(instance, "fmi3FreeInstance", ANY_STATE);
    if (inst == NULL) return;
    free(inst->instance_name);
    free(inst);
}

FMI3_Export fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                                   fmi3Float64 tolerance, fmi3Float64 startTime,
                                                   fmi3Boolean stopTimeDefined, fmi3Float64 stopTime)
{
    Instance *inst = enter(instance, "fmi3EnterInitializationMode", MASK_ENTER_INITIALIZATION);
    /* Fixed-step RK4: the accuracy is set by h_max, not by a tolerance. */
    (void)toleranceDefined;
    (void)tolerance;
    if (inst == NULL) return fmi3Error;
    if (!isfinite(startTime))
        return fail(inst, "fmi3EnterInitializationMode: startTime = %g is not finite", startTime);
    if (stopTimeDefined && !(stopTime >= startTime))
        return fail(inst, "fmi3EnterInitializationMode: stopTime = %.17g is before startTime = %.17g", stopTime,
                    startTime);
    inst->start_time = startTime;
    inst->state = INITIALIZATION_MODE;
    return fmi3OK;
}

FMI3_Export fmi3Status fmi3ExitInitializationMode(fmi3Instance instance)
{
    Instance *inst = enter(instance, "fmi3ExitInitializationMode", MASK_EXIT_INITIALIZATION);
    int bad;
    if (inst == NULL) return fmi3Error;
    bad = first_non_positive(inst->value);
    if (bad >= 0)
        return fail(inst, "fmi3ExitInitializationMode: %s = %.17g must be > 0", variables[bad].name,
                    inst->value[bad]);
    load_initial_states(inst->value);
    inst->time = inst->start_time;
    inst->state = STEP_MODE; /* without event mode, initialization ends in step mode */
    return fmi3OK;
}

FMI3_Export fmi3Status fmi3Terminate(fmi3Instance instance)
{
    Instance *inst = enter(instance, "fmi3Terminate", MASK_TERMINATE);
    if (inst == NULL) return fmi3Error;
    inst->state = TERMINATED;
    return fmi3OK;
}

FMI3_Export fmi3Status fmi3Reset(fmi3Instance instance)
{
    Instance *inst = enter(instance, "fmi3Reset", ANY_STATE);
    if (inst == NULL) return fmi3Error;
    reset_instance(inst);
    return fmi3OK;
}

/* ---------------------------------------------------------------- getting and setting values */

FMI3_Export fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                      size_t nValueReferences, fmi3Float64 values[], size_t nValues)
{
    Instance *inst = enter(instance, "fmi3GetFloat64", MASK_GET);
    size_t i;
    if (inst == NULL) return fmi3Error;
    if (nValueReferences > 0 && (valueReferences == NULL || values == NULL))
        return fail(inst, "fmi3GetFloat64: valueReferences or values is NULL");
    if (nValues != nValueReferences)
        return fail(inst, "fmi3GetFloat64: nValues = %zu for %zu scalar variables", nValues, nValueReferences);
    /* Outputs are calculated from their initial-value parameters, which may have
     * been set since entering initialization mode. */
    if (inst->state == INITIALIZATION_MODE) load_initial_states(inst->value);
    for (i = 0; i < nValueReferences; i++) {
        if (valueReferences[i] == VR_TIME) {
            values[i] = inst->time;
            continue;
        }
        if (valueReferences[i] >= NUM_REALS)
            return fail(inst, "fmi3GetFloat64: no Float64 variable has value reference %u", valueReferences[i]);
        values[i] = inst->value[valueReferences[i]];
    }
    return fmi3OK;
}

FMI3_Export fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                      size_t nValueReferences, const fmi3Float64 values[], size_t nValues)
{
    Instance *inst = enter(instance, "fmi3SetFloat64", MASK_SET);
    size_t i;
    if (inst == NULL) return fmi3Error;
    if (nValueReferences > 0 && (valueReferences == NULL || values == NULL))
        return fail(inst, "fmi3SetFloat64: valueReferences or values is NULL");
    if (nValues != nValueReferences)
        return fail(inst, "fmi3SetFloat64: nValues = %zu for %zu scalar variables", nValues, nValueReferences);
    /* Check every value before storing any, so a refused call changes nothing. */
    for (i = 0; i < nValueReferences; i++) {
        const VariableInfo *var;
        if (valueReferences[i] == VR_TIME) return fail(inst, "fmi3SetFloat64: time is the independent variable");
        if (valueReferences[i] >= NUM_REALS)
            return fail(inst, "fmi3SetFloat64: no Float64 variable has value reference %u", valueReferences[i]);
        var = &variables[valueReferences[i]];
        if (!isfinite(values[i])) return fail(inst, "fmi3SetFloat64: %s = %g is not finite", var->name, values[i]);
        if (var->causality == CAUSALITY_OUTPUT)
            return fail(inst, "fmi3SetFloat64: %s = %.17g refused: %s is an output", var->name, values[i], var->name);
        if (var->causality == CAUSALITY_PARAMETER && !(inst->state & MASK_SET_PARAMETER))
            return fail(inst, "fmi3SetFloat64: %s = %.17g refused: %s is a fixed parameter and the state is %s",
                        var->name, values[i], var->name, state_name(inst->state));
    }
    for (i = 0; i < nValueReferences; i++) inst->value[valueReferences[i]] = values[i];
    return fmi3OK;
}

/* The model has Float64 variables only: any other type's value reference is unknown. */
static fmi3Status no_such_variables(fmi3Instance instance, const char *function, unsigned allowed,
                                    const char *type, const fmi3ValueReference vr[], size_t nvr)
{
    Instance *inst = enter(instance, function, allowed);
    if (inst == NULL) return fmi3Error;
    if (nvr == 0) return fmi3OK;
    if (vr == NULL) return fail(inst, "%s: valueReferences is NULL", function);
    return fail(inst, "%s: no %s variable has value reference %u", function, type, vr[0]);
}

#define NO_SUCH_GETTER(Type, CType)                                                                       \
    FMI3_Export fmi3Status fmi3Get##Type(fmi3Instance instance, const fmi3ValueReference valueReferences[], \
                                         size_t nValueReferences, CType values[], size_t nValues)         \
    {                                                                                                     \
        (void)values;                                                                                     \
        (void)nValues;                                                                                    \
        return no_such_variables(instance, "fmi3Get" #Type, MASK_GET, #Type, valueReferences,             \
                                 nValueReferences);                                                       \
    }
#define NO_SUCH_SETTER(Type, CType)                                                                       \
    FMI3_Export fmi3Status fmi3Set##Type(fmi3Instance instance, const fmi3ValueReference valueReferences[], \
                                         size_t nValueReferences, const CType values[], size_t nValues)   \
    {                                                                                                     \
        (void)values;                                                                                     \
        (void)nValues;                                                                                    \
        return no_such_variables(instance, "fmi3Set" #Type, MASK_SET, #Type, valueReferences,             \
                                 nValueReferences);                                                       \
    }

NO_SUCH_GETTER(Float32, fmi3Float32)
NO_SUCH_GETTER(Int8, fmi3Int8)
NO_SUCH_GETTER(UInt8, fmi3UInt8)
NO_SUCH_GETTER(Int16, fmi3Int16)
NO_SUCH_GETTER(UInt16, fmi3UInt16)
NO_SUCH_GETTER(Int32, fmi3Int32)
NO_SUCH_GETTER(UInt32, fmi3UInt32)
NO_SUCH_GETTER(Int64, fmi3Int64)
NO_SUCH_GETTER(UInt64, fmi3UInt64)
NO_SUCH_GETTER(Boolean, fmi3Boolean)
NO_SUCH_GETTER(String, fmi3String)
NO_SUCH_SETTER(Float32, fmi3Float32)
NO_SUCH_SETTER(Int8, fmi3Int8)
NO_SUCH_SETTER(UInt8, fmi3UInt8)
NO_SUCH_SETTER(Int16, fmi3Int16)
NO_SUCH_SETTER(UInt16, fmi3UInt16)
NO_SUCH_SETTER(Int32, fmi3Int32)
NO_SUCH_SETTER(UInt32, fmi3UInt32)
NO_SUCH_SETTER(Int64, fmi3Int64)
NO_SUCH_SETTER(UInt64, fmi3UInt64)
NO_SUCH_SETTER(Boolean, fmi3Boolean)
NO_SUCH_SETTER(String, fmi3String)

FMI3_Export fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                     size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                                     size_t nValues)
{
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return no_such_variables(instance, "fmi3GetBinary", MASK_GET, "Binary", valueReferences, nValueReferences);
}

FMI3_Export fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                     size_t nValueReferences, const size_t valueSizes[], const fmi3Binary values[],
                                     size_t nValues)
{
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return no_such_variables(instance, "fmi3SetBinary", MASK_SET, "Binary", valueReferences, nValueReferences);
}

FMI3_Export fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, fmi3Clock values[])
{
    (void)values;
    return no_such_variables(instance, "fmi3GetClock", MASK_GET, "Clock", valueReferences, nValueReferences);
}

FMI3_Export fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Clock values[])
{
    (void)values;
    return no_such_variables(instance, "fmi3SetClock", MASK_SET, "Clock", valueReferences, nValueReferences);
}

/* ---------------------------------------------------------------- capabilities not offered */

/* Capabilities declared false or absent in modelDescription.xml: an importer must not call these. */
static fmi3Status unsupported(fmi3Instance instance, const char *function, const char *capability)
{
    Instance *inst = enter(instance, function, ANY_STATE);
    if (inst == NULL) return fmi3Error;
    return fail(inst, "%s: not supported (%s)", function, capability);
}

FMI3_Export fmi3Status fmi3EnterEventMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterEventMode", "hasEventMode is false");
}

FMI3_Export fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                                           size_t *nDependencies)
{
    (void)valueReference;
    (void)nDependencies;
    return unsupported(instance, "fmi3GetNumberOfVariableDependencies", "providesPerElementDependencies is false");
}

FMI3_Export fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                                   size_t elementIndicesOfDependent[],
                                                   fmi3ValueReference independents[],
                                                   size_t elementIndicesOfIndependents[],
                                                   fmi3DependencyKind dependencyKinds[], size_t nDependencies)
{
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    return unsupported(instance, "fmi3GetVariableDependencies", "providesPerElementDependencies is false");
}

FMI3_Export fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    (void)FMUState;
    return unsupported(instance, "fmi3GetFMUState", "canGetAndSetFMUState is false");
}

FMI3_Export fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState)
{
    (void)FMUState;
    return unsupported(instance, "fmi3SetFMUState", "canGetAndSetFMUState is false");
}

FMI3_Export fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    (void)FMUState;
    return unsupported(instance, "fmi3FreeFMUState", "canGetAndSetFMUState is false");
}

FMI3_Export fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size)
{
    (void)FMUState;
    (void)size;
    return unsupported(instance, "fmi3SerializedFMUStateSize", "canSerializeFMUState is false");
}

FMI3_Export fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                             fmi3Byte serializedState[], size_t size)
{
    (void)FMUState;
    (void)serializedState;
    (void)size;
    return unsupported(instance, "fmi3SerializeFMUState", "canSerializeFMUState is false");
}

FMI3_Export fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                               fmi3FMUState *FMUState)
{
    (void)serializedState;
    (void)size;
    (void)FMUState;
    return unsupported(instance, "fmi3DeserializeFMUState", "canSerializeFMUState is false");
}

FMI3_Export fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                                    fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetDirectionalDerivative", "providesDirectionalDerivatives is false");
}

FMI3_Export fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                                size_t nUnknowns, const fmi3ValueReference knowns[],
                                                size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                                fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetAdjointDerivative", "providesAdjointDerivatives is false");
}

FMI3_Export fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterConfigurationMode", "the model has no structural parameters");
}

FMI3_Export fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3ExitConfigurationMode", "the model has no structural parameters");
}

FMI3_Export fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                              size_t nValueReferences, fmi3Float64 intervals[],
                                              fmi3IntervalQualifier qualifiers[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalDecimal", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                               size_t nValueReferences, fmi3UInt64 counters[],
                                               fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalFraction", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                           size_t nValueReferences, fmi3Float64 shifts[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return unsupported(instance, "fmi3GetShiftDecimal", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                            size_t nValueReferences, fmi3UInt64 counters[],
                                            fmi3UInt64 resolutions[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3GetShiftFraction", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                              size_t nValueReferences, const fmi3Float64 intervals[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    return unsupported(instance, "fmi3SetIntervalDecimal", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                               size_t nValueReferences, const fmi3UInt64 counters[],
                                               const fmi3UInt64 resolutions[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3SetIntervalFraction", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                           size_t nValueReferences, const fmi3Float64 shifts[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return unsupported(instance, "fmi3SetShiftDecimal", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                            size_t nValueReferences, const fmi3UInt64 counters[],
                                            const fmi3UInt64 resolutions[])
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3SetShiftFraction", "the model has no clocks");
}

FMI3_Export fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EvaluateDiscreteStates", "the model has no discrete states");
}

FMI3_Export fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                                fmi3Boolean *terminateSimulation,
                                                fmi3Boolean *nominalsOfContinuousStatesChanged,
                                                fmi3Boolean *valuesOfContinuousStatesChanged,
                                                fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime)
{
    (void)discreteStatesNeedUpdate;
    (void)terminateSimulation;
    (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged;
    (void)nextEventTimeDefined;
    (void)nextEventTime;
    return unsupported(instance, "fmi3UpdateDiscreteStates", "hasEventMode is false");
}

/* Model exchange: not offered (no ModelExchange element). */

FMI3_Export fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterContinuousTimeMode", "co-simulation only");
}

FMI3_Export fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                                   fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                                   fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    return unsupported(instance, "fmi3CompletedIntegratorStep", "co-simulation only");
}

FMI3_Export fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time)
{
    (void)time;
    return unsupported(instance, "fmi3SetTime", "co-simulation only");
}

FMI3_Export fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                               size_t nContinuousStates)
{
    (void)continuousStates;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3SetContinuousStates", "co-simulation only");
}

FMI3_Export fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives_out[],
                                                         size_t nContinuousStates)
{
    (void)derivatives_out;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStateDerivatives", "co-simulation only");
}

FMI3_Export fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                              size_t nEventIndicators)
{
    (void)eventIndicators;
    (void)nEventIndicators;
    return unsupported(instance, "fmi3GetEventIndicators", "co-simulation only");
}

FMI3_Export fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                               size_t nContinuousStates)
{
    (void)continuousStates;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStates", "co-simulation only");
}

FMI3_Export fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                                         size_t nContinuousStates)
{
    (void)nominals;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNominalsOfContinuousStates", "co-simulation only");
}

FMI3_Export fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators)
{
    (void)nEventIndicators;
    return unsupported(instance, "fmi3GetNumberOfEventIndicators", "co-simulation only");
}

FMI3_Export fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates)
{
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNumberOfContinuousStates", "co-simulation only");
}

FMI3_Export fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                                  fmi3Float64 activationTime)
{
    (void)clockReference;
    (void)activationTime;
    return unsupported(instance, "fmi3ActivateModelPartition", "co-simulation only");
}

/* ---------------------------------------------------------------- co-simulation */

FMI3_Export fmi3Status fmi3EnterStepMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterStepMode", "hasEventMode is false: initialization ends in step mode");
}

FMI3_Export fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                                size_t nValueReferences, const fmi3Int32 orders[],
                                                fmi3Float64 values[], size_t nValues)
{
    (void)valueReferences;
    (void)nValueReferences;
    (void)orders;
    (void)values;
    (void)nValues;
    return unsupported(instance, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder is 0");
}

FMI3_Export fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                                  fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                  fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                                  fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime)
{
    Instance *inst = enter(instance, "fmi3DoStep", MASK_DO_STEP);
    const double t = currentCommunicationPoint, h = communicationStepSize;
    StepFailure failure;
    unsigned long n;
    (void)noSetFMUStatePriorToCurrentPoint; /* no FMU state is kept */
    if (inst == NULL) return fmi3Error;
    if (eventHandlingNeeded == NULL || terminateSimulation == NULL || earlyReturn == NULL ||
        lastSuccessfulTime == NULL)
        return fail(inst, "fmi3DoStep: an output argument is NULL");
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = inst->time;
    if (!(h > 0.0) || !isfinite(h))
        return fail(inst, "fmi3DoStep: communicationStepSize = %.17g must be finite and > 0", h);
    if (!isfinite(t) || fabs(t - inst->time) > TIME_TOLERANCE * fmax(1.0, fabs(inst->time)))
        return fail(inst, "fmi3DoStep: currentCommunicationPoint = %.17g, but the last step ended at %.17g", t,
                    inst->time);
    n = substeps(h, inst->value[VR_MAX_STEP]);
    if (n == 0)
        return fail(inst, "fmi3DoStep: communicationStepSize = %.17g needs more than %g sub-steps of %s = %.17g", h,
                    MAX_SUBSTEPS, variables[VR_MAX_STEP].name, inst->value[VR_MAX_STEP]);
    if (rk4_step(inst->value, h, n, &failure)) {
        /* The state of the communication point is kept for the importer to read. */
        log_to(inst->log_message, inst->environment, inst->instance_name, fmi3Discard, "logStatusDiscard",
               "fmi3DoStep: %s = %g at t = %.17g (sub-step %lu of %lu from t = %.17g); state kept at t = %.17g",
               variables[states[failure.state].vr].name, failure.value, t + (double)failure.substep * (h / (double)n),
               failure.substep, n, t, t);
        *terminateSimulation = fmi3True;
        inst->state = STEP_FAILED;
        return fmi3Discard;
    }
    inst->time = t + h;
    *lastSuccessfulTime = inst->time;
    return fmi3OK;
}
