/*
 * What a model folder provides to the shared FMI 2 code (fmi2_slave.c).
 *
 * variables.h is generated from the model's variables.toml: the value-reference
 * enum VR_<name>, NUM_REALS, NUM_STATES, VR_MAX_STEP, MODEL_IDENTIFIER,
 * INSTANTIATION_TOKEN and the X-macro tables MODEL_VARIABLES and MODEL_STATES.
 */
#ifndef MODEL_H
#define MODEL_H

#include "variables.h"

/*
 * Right-hand side of the model's ODE, called by the RK4 integrator.
 * w[NUM_REALS]: all Real variables by value reference; the state slots hold the
 * current RK4 stage, inputs and parameters are those of the communication step.
 * der[NUM_REALS]: write d(state)/dt into der[VR_<state>] for every state (the
 * other slots are ignored). Must not keep pointers or state between calls.
 */
void model_derivatives(const double w[], double der[]);

#endif
