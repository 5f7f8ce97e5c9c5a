/*
 * FMI 2.0 co-simulation boilerplate shared by every model in fmu_build: the call
 * order state machine, get/set by value reference, fixed-step RK4 and logging.
 * Nothing here is model specific: a model supplies the generated variables.h and
 * model_derivatives() (see model.h).
 *
 * Every fmi2Error is logged through the logger callback (whatever loggingOn says,
 * so that a master always learns why) and leaves the instance in the error state,
 * from which only getters, fmi2Reset and fmi2FreeInstance are accepted.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "engine.h"
#include "fmi2Functions.h"

/* Must match LOG_CATEGORIES in fmu_build/_codegen.py (modelDescription.xml). */
static const char *const log_categories[] = {"logStatusError", "logStatusDiscard", "logCalls"};
#define NUM_LOG_CATEGORIES (sizeof log_categories / sizeof log_categories[0])

/* Bit masks, so that each function states its allowed states as one constant. */
typedef enum {
    INSTANTIATED = 1 << 0,
    INITIALIZATION_MODE = 1 << 1,
    STEP_COMPLETE = 1 << 2,
    STEP_FAILED = 1 << 3,
    TERMINATED = 1 << 4,
    ERROR_STATE = 1 << 5
} ModelState;

/* Allowed states per function, from the co-simulation state machine of FMI 2.0 (4.2.4). */
#define ANY_STATE (INSTANTIATED | INITIALIZATION_MODE | STEP_COMPLETE | STEP_FAILED | TERMINATED | ERROR_STATE)
#define MASK_SETUP_EXPERIMENT INSTANTIATED
#define MASK_ENTER_INITIALIZATION INSTANTIATED
#define MASK_EXIT_INITIALIZATION INITIALIZATION_MODE
#define MASK_TERMINATE (STEP_COMPLETE | STEP_FAILED)
#define MASK_GET (INITIALIZATION_MODE | STEP_COMPLETE | STEP_FAILED | TERMINATED | ERROR_STATE)
#define MASK_SET (INSTANTIATED | INITIALIZATION_MODE | STEP_COMPLETE)
#define MASK_SET_PARAMETER (INSTANTIATED | INITIALIZATION_MODE)
#define MASK_DO_STEP STEP_COMPLETE
#define MASK_GET_STATUS (STEP_COMPLETE | STEP_FAILED | TERMINATED)

#define LOG_BUFFER_SIZE 1024

typedef struct {
    char *instance_name;
    const fmi2CallbackFunctions *functions;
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
    case STEP_COMPLETE: return "stepComplete";
    case STEP_FAILED: return "stepFailed";
    case TERMINATED: return "terminated";
    case ERROR_STATE: return "error";
    }
    return "unknown";
}

/* Loggers treat the message as a printf format (fmpy's proxy, most C masters):
 * double every '%' so that text from the caller cannot inject conversions. */
static void escape_percent(const char *in, char *out, size_t out_size)
{
    size_t j = 0;
    for (; *in != '\0' && j + 2 < out_size; in++) {
        out[j++] = *in;
        if (*in == '%') out[j++] = '%';
    }
    out[j] = '\0';
}

static void vlog(const fmi2CallbackFunctions *functions, const char *instance_name, fmi2Status status,
                 const char *category, const char *format, va_list args)
{
    char message[LOG_BUFFER_SIZE];
    char escaped[2 * LOG_BUFFER_SIZE];
    if (functions == NULL || functions->logger == NULL) return;
    vsnprintf(message, sizeof message, format, args);
    escape_percent(message, escaped, sizeof escaped);
    functions->logger(functions->componentEnvironment, instance_name, status, category, escaped);
}

static void log_to(const fmi2CallbackFunctions *functions, const char *instance_name, fmi2Status status,
                   const char *category, const char *format, ...)
{
    va_list args;
    va_start(args, format);
    vlog(functions, instance_name, status, category, format, args);
    va_end(args);
}

/* Logs the error, moves the instance to the error state and returns fmi2Error. */
static fmi2Status fail(Instance *inst, const char *format, ...)
{
    va_list args;
    va_start(args, format);
    vlog(inst->functions, inst->instance_name, fmi2Error, "logStatusError", format, args);
    va_end(args);
    inst->state = ERROR_STATE;
    return fmi2Error;
}

/* The common entry of every function taking a component: NULL when the call must
 * be refused (NULL component, or a state the function is not allowed in). */
static Instance *enter(fmi2Component c, const char *function, unsigned allowed)
{
    Instance *inst = (Instance *)c;
    if (inst == NULL) return NULL;
    if (!(inst->state & allowed)) {
        fail(inst, "%s: not allowed in state %s", function, state_name(inst->state));
        return NULL;
    }
    if (inst->log_calls) log_to(inst->functions, inst->instance_name, fmi2OK, "logCalls", "%s", function);
    return inst;
}

/* ---------------------------------------------------------------- common functions */

FMI2_Export const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

FMI2_Export const char *fmi2GetVersion(void) { return fmi2Version; }

FMI2_Export fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                           const fmi2String categories[])
{
    Instance *inst = enter(c, "fmi2SetDebugLogging", ANY_STATE);
    size_t i, j;
    int log_calls = 0;
    if (inst == NULL) return fmi2Error;
    if (nCategories > 0 && categories == NULL) return fail(inst, "fmi2SetDebugLogging: categories is NULL");
    for (i = 0; i < nCategories; i++) {
        for (j = 0; j < NUM_LOG_CATEGORIES; j++)
            if (categories[i] != NULL && strcmp(categories[i], log_categories[j]) == 0) break;
        if (j == NUM_LOG_CATEGORIES)
            return fail(inst, "fmi2SetDebugLogging: unknown log category %s",
                        categories[i] != NULL ? categories[i] : "(NULL)");
        if (strcmp(log_categories[j], "logCalls") == 0) log_calls = 1;
    }
    /* Errors and discards are always reported; only the call trace is switchable. */
    inst->log_calls = loggingOn && (nCategories == 0 || log_calls);
    return fmi2OK;
}

FMI2_Export fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                          fmi2String fmuResourceLocation,
                                          const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                          fmi2Boolean loggingOn)
{
    const char *name = instanceName != NULL ? instanceName : "(NULL)";
    Instance *inst;
    (void)fmuResourceLocation; /* the model needs no resources */
    (void)visible;
    if (functions == NULL) return NULL;
    if (functions->allocateMemory == NULL || functions->freeMemory == NULL) {
        log_to(functions, name, fmi2Error, "logStatusError",
               "fmi2Instantiate: allocateMemory and freeMemory are required");
        return NULL;
    }
    if (instanceName == NULL || instanceName[0] == '\0') {
        log_to(functions, name, fmi2Error, "logStatusError", "fmi2Instantiate: instanceName is empty");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        log_to(functions, name, fmi2Error, "logStatusError",
               "fmi2Instantiate: %s supports co-simulation only, fmuType = %d", MODEL_IDENTIFIER,
               (int)fmuType);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        log_to(functions, name, fmi2Error, "logStatusError",
               "fmi2Instantiate: GUID %s does not match this binary's %s", fmuGUID != NULL ? fmuGUID : "(NULL)",
               INSTANTIATION_TOKEN);
        return NULL;
    }
    inst = (Instance *)functions->allocateMemory(1, sizeof(Instance));
    if (inst == NULL) return NULL;
    inst->instance_name = (char *)functions->allocateMemory(strlen(instanceName) + 1, 1);
    if (inst->instance_name == NULL) {
        functions->freeMemory(inst);
        return NULL;
    }
    strcpy(inst->instance_name, instanceName);
    inst->functions = functions;
    inst->log_calls = loggingOn != fmi2False;
    inst->state = INSTANTIATED;
    load_start_values(inst->value);
    inst->start_time = 0.0;
    inst->time = 0.0;
    return inst;
}

FMI2_Export void fmi2FreeInstance(fmi2Component c)
{
    Instance *inst = enter(c, "fmi2FreeInstance", ANY_STATE);
    if (inst == NULL) return;
    inst->functions->freeMemory(inst->instance_name);
    inst->functions->freeMemory(inst);
}

FMI2_Export fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                           fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Instance *inst = enter(c, "fmi2SetupExperiment", MASK_SETUP_EXPERIMENT);
    /* Fixed-step RK4: the accuracy is set by h_max, not by a tolerance. */
    (void)toleranceDefined;
    (void)tolerance;
    if (inst == NULL) return fmi2Error;
    if (!isfinite(startTime)) return fail(inst, "fmi2SetupExperiment: startTime = %g is not finite", startTime);
    if (stopTimeDefined && !(stopTime >= startTime))
        return fail(inst, "fmi2SetupExperiment: stopTime = %.17g is before startTime = %.17g", stopTime,
                    startTime);
    inst->start_time = startTime;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    Instance *inst = enter(c, "fmi2EnterInitializationMode", MASK_ENTER_INITIALIZATION);
    if (inst == NULL) return fmi2Error;
    inst->state = INITIALIZATION_MODE;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Instance *inst = enter(c, "fmi2ExitInitializationMode", MASK_EXIT_INITIALIZATION);
    int bad;
    if (inst == NULL) return fmi2Error;
    bad = first_non_positive(inst->value);
    if (bad >= 0)
        return fail(inst, "fmi2ExitInitializationMode: %s = %.17g must be > 0", variables[bad].name,
                    inst->value[bad]);
    load_initial_states(inst->value);
    inst->time = inst->start_time;
    inst->state = STEP_COMPLETE;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2Terminate(fmi2Component c)
{
    Instance *inst = enter(c, "fmi2Terminate", MASK_TERMINATE);
    if (inst == NULL) return fmi2Error;
    inst->state = TERMINATED;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *inst = enter(c, "fmi2Reset", ANY_STATE);
    if (inst == NULL) return fmi2Error;
    load_start_values(inst->value);
    inst->start_time = 0.0;
    inst->time = 0.0;
    inst->state = INSTANTIATED;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    Instance *inst = enter(c, "fmi2GetReal", MASK_GET);
    size_t i;
    if (inst == NULL) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fail(inst, "fmi2GetReal: vr or value is NULL");
    /* Outputs are calculated from their initial-value parameters, which may have
     * been set since entering initialization mode. */
    if (inst->state == INITIALIZATION_MODE) load_initial_states(inst->value);
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= NUM_REALS) return fail(inst, "fmi2GetReal: no Real variable has value reference %u", vr[i]);
        value[i] = inst->value[vr[i]];
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                   const fmi2Real value[])
{
    Instance *inst = enter(c, "fmi2SetReal", MASK_SET);
    size_t i;
    if (inst == NULL) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fail(inst, "fmi2SetReal: vr or value is NULL");
    /* Check every value before storing any, so a refused call changes nothing. */
    for (i = 0; i < nvr; i++) {
        const VariableInfo *var;
        if (vr[i] >= NUM_REALS) return fail(inst, "fmi2SetReal: no Real variable has value reference %u", vr[i]);
        var = &variables[vr[i]];
        if (!isfinite(value[i])) return fail(inst, "fmi2SetReal: %s = %g is not finite", var->name, value[i]);
        if (var->causality == CAUSALITY_OUTPUT)
            return fail(inst, "fmi2SetReal: %s = %.17g refused: %s is an output", var->name, value[i], var->name);
        if (var->causality == CAUSALITY_PARAMETER && !(inst->state & MASK_SET_PARAMETER))
            return fail(inst, "fmi2SetReal: %s = %.17g refused: %s is a fixed parameter and the state is %s",
                        var->name, value[i], var->name, state_name(inst->state));
    }
    for (i = 0; i < nvr; i++) inst->value[vr[i]] = value[i];
    return fmi2OK;
}

/* The model has Real variables only: any Integer, Boolean or String reference is unknown. */
static fmi2Status no_such_variables(fmi2Component c, const char *function, unsigned allowed, const char *type,
                                    const fmi2ValueReference vr[], size_t nvr)
{
    Instance *inst = enter(c, function, allowed);
    if (inst == NULL) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    if (vr == NULL) return fail(inst, "%s: vr is NULL", function);
    return fail(inst, "%s: no %s variable has value reference %u", function, type, vr[0]);
}

FMI2_Export fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                      fmi2Integer value[])
{
    (void)value;
    return no_such_variables(c, "fmi2GetInteger", MASK_GET, "Integer", vr, nvr);
}

FMI2_Export fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                      fmi2Boolean value[])
{
    (void)value;
    return no_such_variables(c, "fmi2GetBoolean", MASK_GET, "Boolean", vr, nvr);
}

FMI2_Export fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                     fmi2String value[])
{
    (void)value;
    return no_such_variables(c, "fmi2GetString", MASK_GET, "String", vr, nvr);
}

FMI2_Export fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                      const fmi2Integer value[])
{
    (void)value;
    return no_such_variables(c, "fmi2SetInteger", MASK_SET, "Integer", vr, nvr);
}

FMI2_Export fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                      const fmi2Boolean value[])
{
    (void)value;
    return no_such_variables(c, "fmi2SetBoolean", MASK_SET, "Boolean", vr, nvr);
}

FMI2_Export fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                     const fmi2String value[])
{
    (void)value;
    return no_such_variables(c, "fmi2SetString", MASK_SET, "String", vr, nvr);
}

/* Capabilities declared false in modelDescription.xml: a master must not call these. */
static fmi2Status unsupported(fmi2Component c, const char *function, const char *capability)
{
    Instance *inst = enter(c, function, ANY_STATE);
    if (inst == NULL) return fmi2Error;
    return fail(inst, "%s: not supported (%s)", function, capability);
}

FMI2_Export fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    (void)FMUstate;
    return unsupported(c, "fmi2GetFMUstate", "canGetAndSetFMUstate is false");
}

FMI2_Export fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    (void)FMUstate;
    return unsupported(c, "fmi2SetFMUstate", "canGetAndSetFMUstate is false");
}

FMI2_Export fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    (void)FMUstate;
    return unsupported(c, "fmi2FreeFMUstate", "canGetAndSetFMUstate is false");
}

FMI2_Export fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    (void)FMUstate;
    (void)size;
    return unsupported(c, "fmi2SerializedFMUstateSize", "canSerializeFMUstate is false");
}

FMI2_Export fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                             size_t size)
{
    (void)FMUstate;
    (void)serializedState;
    (void)size;
    return unsupported(c, "fmi2SerializeFMUstate", "canSerializeFMUstate is false");
}

FMI2_Export fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                               fmi2FMUstate *FMUstate)
{
    (void)serializedState;
    (void)size;
    (void)FMUstate;
    return unsupported(c, "fmi2DeSerializeFMUstate", "canSerializeFMUstate is false");
}

FMI2_Export fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                                    size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                                    size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return unsupported(c, "fmi2GetDirectionalDerivative", "providesDirectionalDerivative is false");
}

/* ---------------------------------------------------------------- co-simulation */

FMI2_Export fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                                   const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives", "canInterpolateInputs is false");
}

FMI2_Export fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                                    const fmi2Integer order[], fmi2Real value[])
{
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives", "maxOutputDerivativeOrder is 0");
}

FMI2_Export fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                                  fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *inst = enter(c, "fmi2DoStep", MASK_DO_STEP);
    const double t = currentCommunicationPoint, h = communicationStepSize;
    StepFailure failure;
    unsigned long n;
    (void)noSetFMUStatePriorToCurrentPoint; /* no FMU state is kept */
    if (inst == NULL) return fmi2Error;
    if (!(h > 0.0) || !isfinite(h))
        return fail(inst, "fmi2DoStep: communicationStepSize = %.17g must be finite and > 0", h);
    if (!isfinite(t) || fabs(t - inst->time) > TIME_TOLERANCE * fmax(1.0, fabs(inst->time)))
        return fail(inst, "fmi2DoStep: currentCommunicationPoint = %.17g, but the last step ended at %.17g", t,
                    inst->time);
    n = substeps(h, inst->value[VR_MAX_STEP]);
    if (n == 0)
        return fail(inst, "fmi2DoStep: communicationStepSize = %.17g needs more than %g sub-steps of %s = %.17g", h,
                    MAX_SUBSTEPS, variables[VR_MAX_STEP].name, inst->value[VR_MAX_STEP]);
    if (rk4_step(inst->value, h, n, &failure)) {
        /* The state of the communication point is kept; the master may read it,
         * and fmi2GetBooleanStatus(fmi2Terminated) then reports true. */
        log_to(inst->functions, inst->instance_name, fmi2Discard, "logStatusDiscard",
               "fmi2DoStep: %s = %g at t = %.17g (sub-step %lu of %lu from t = %.17g); state kept at t = %.17g",
               variables[states[failure.state].vr].name, failure.value, t + (double)failure.substep * (h / (double)n),
               failure.substep, n, t, t);
        inst->state = STEP_FAILED;
        return fmi2Discard;
    }
    inst->time = t + h;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2CancelStep(fmi2Component c)
{
    return unsupported(c, "fmi2CancelStep", "canRunAsynchronuously is false");
}

/* Status queries answer what they can; anything else is fmi2Discard, as FMI 2.0
 * prescribes for status information that is not available. */
static fmi2Status status_not_available(fmi2Component c, const char *function, int kind)
{
    Instance *inst = enter(c, function, MASK_GET_STATUS);
    if (inst == NULL) return fmi2Error;
    log_to(inst->functions, inst->instance_name, fmi2Discard, "logStatusDiscard",
           "%s: status kind %d is not available", function, kind);
    return fmi2Discard;
}

FMI2_Export fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)value;
    return status_not_available(c, "fmi2GetStatus", (int)s);
}

FMI2_Export fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *inst;
    if (s != fmi2LastSuccessfulTime || value == NULL) return status_not_available(c, "fmi2GetRealStatus", (int)s);
    inst = enter(c, "fmi2GetRealStatus", MASK_GET_STATUS);
    if (inst == NULL) return fmi2Error;
    *value = inst->time;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)value;
    return status_not_available(c, "fmi2GetIntegerStatus", (int)s);
}

FMI2_Export fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    Instance *inst;
    if (s != fmi2Terminated || value == NULL) return status_not_available(c, "fmi2GetBooleanStatus", (int)s);
    inst = enter(c, "fmi2GetBooleanStatus", MASK_GET_STATUS);
    if (inst == NULL) return fmi2Error;
    *value = inst->state == STEP_FAILED ? fmi2True : fmi2False;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)value;
    return status_not_available(c, "fmi2GetStringStatus", (int)s);
}
