/*
 * Test-only FMI 2.0 hull that fails on demand, the ways third-party FMUs do. It is
 * the project's shared boilerplate (fmu_build/fmi2/fmi2_slave.c, copied beside this
 * file as fmi2_slave_impl.h by tests/faulty_fmu/build.py, so it is compiled once,
 * here) with four functions wrapped; the usv3dof equations are untouched.
 *
 * The parameters fault_time [s] and fault_kind choose what the first fmi2DoStep
 * ending after fault_time does (fault_kind 0: nothing):
 *   1  the state x turns NaN, reported as fmi2OK (an FMU that checks nothing);
 *   2  fmi2Fatal. FMI 2.0 (2.1.3): "It is not possible to call any other function
 *      for any of the FMU instances", since Fatal means corrupt memory. Here every
 *      instance is marked corrupt, and any later call to any of them aborts the
 *      process, as a real corrupt FMU would crash it;
 *   3  fmi2Error. FMI 2.0 (2.1.3) then allows only fmi2Reset, fmi2FreeInstance and
 *      the getters: a later fmi2Terminate aborts the process.
 */
#include <stdio.h>
#include <stdlib.h>

#include "fmi2Functions.h"

/* Rename the wrapped functions of the boilerplate (the header's macros map each
 * name to itself), so that the wrappers below take the exported names. */
#undef fmi2Instantiate
#undef fmi2FreeInstance
#undef fmi2Terminate
#undef fmi2DoStep
#define fmi2Instantiate shared_fmi2Instantiate
#define fmi2FreeInstance shared_fmi2FreeInstance
#define fmi2Terminate shared_fmi2Terminate
#define fmi2DoStep shared_fmi2DoStep
#include "fmi2_slave_impl.h"
#undef fmi2Instantiate
#undef fmi2FreeInstance
#undef fmi2Terminate
#undef fmi2DoStep

#define FAULT_NAN_OK 1
#define FAULT_FATAL 2
#define FAULT_ERROR 3
#define MAX_LIVE 64

static Instance *live[MAX_LIVE];
static int corrupt = 0;

static void crash(const char *function, const char *why)
{
    fprintf(stderr, "faulty_hull: %s called %s: aborting, as a corrupt FMU would crash\n", function, why);
    fflush(stderr);
    abort();
}

/* Every function of the boilerplate starts with enter(), which refuses a state
 * outside its mask and logs why: an instance with no state and this logger
 * crashes on any call. */
static void corrupt_logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                           fmi2String message, ...)
{
    (void)env;
    (void)name;
    (void)status;
    (void)category;
    crash(message, "after fmi2Fatal");
}

static const fmi2CallbackFunctions corrupt_functions = {corrupt_logger, NULL, NULL, NULL, NULL};

FMI2_Export fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                          fmi2String fmuResourceLocation,
                                          const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                          fmi2Boolean loggingOn)
{
    Instance *inst;
    size_t i;
    if (corrupt) crash("fmi2Instantiate", "after fmi2Fatal");
    inst = (Instance *)shared_fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, functions,
                                              visible, loggingOn);
    for (i = 0; inst != NULL && i < MAX_LIVE; i++)
        if (live[i] == NULL) {
            live[i] = inst;
            break;
        }
    return inst;
}

FMI2_Export void fmi2FreeInstance(fmi2Component c)
{
    size_t i;
    for (i = 0; i < MAX_LIVE; i++)
        if (live[i] == c) live[i] = NULL;
    shared_fmi2FreeInstance(c);
}

FMI2_Export fmi2Status fmi2Terminate(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (inst != NULL && inst->state == ERROR_STATE) crash("fmi2Terminate", "after fmi2Error");
    return shared_fmi2Terminate(c);
}

FMI2_Export fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                                  fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *inst = (Instance *)c;
    const int kind = inst != NULL ? (int)inst->value[VR_fault_kind] : 0;
    size_t i;
    fmi2Status status;
    if (kind == 0 || inst->state != STEP_COMPLETE
        || currentCommunicationPoint + communicationStepSize <= inst->value[VR_fault_time])
        return shared_fmi2DoStep(c, currentCommunicationPoint, communicationStepSize,
                                 noSetFMUStatePriorToCurrentPoint);
    switch (kind) {
    case FAULT_NAN_OK:
        status = shared_fmi2DoStep(c, currentCommunicationPoint, communicationStepSize,
                                   noSetFMUStatePriorToCurrentPoint);
        inst->value[VR_x] = NAN;
        return status;
    case FAULT_FATAL:
        log_to(inst->functions, inst->instance_name, fmi2Fatal, "logStatusFatal",
               "fmi2DoStep: injected fmi2Fatal at t = %.17g", currentCommunicationPoint);
        corrupt = 1;
        for (i = 0; i < MAX_LIVE; i++)
            if (live[i] != NULL) {
                live[i]->state = (ModelState)0;
                live[i]->functions = &corrupt_functions;
            }
        return fmi2Fatal;
    default:
        return fail(inst, "fmi2DoStep: injected fmi2Error at t = %.17g", currentCommunicationPoint);
    }
}
