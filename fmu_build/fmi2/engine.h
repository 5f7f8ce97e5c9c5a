/*
 * The FMI-version-independent core of the shared boilerplate: the variable and
 * state tables built from the generated variables.h, start values, the check of
 * positive parameters and the fixed-step RK4 integrator. Included once, by the
 * FMI 2 (fmi2_slave.c) or the FMI 3 (fmi3_slave.c) API layer of an FMU; every
 * function here is used by both, so none is ever unused.
 */
#ifndef ENGINE_H
#define ENGINE_H

#include <math.h>
#include <stddef.h>
#include <string.h>

#include "model.h"

typedef enum {
    CAUSALITY_PARAMETER, /* variability fixed: settable before exitInitializationMode */
    CAUSALITY_INPUT,     /* variability continuous: settable until terminated */
    CAUSALITY_OUTPUT     /* an RK4 state: never settable */
} Causality;

typedef struct {
    const char *name;
    Causality causality;
    double start;
    int must_be_positive; /* checked at exitInitializationMode */
} VariableInfo;

typedef struct {
    unsigned int vr;
    unsigned int initial_vr; /* the parameter the state starts from */
} StateInfo;

#define AS_VARIABLE_INFO(name, causality, start, positive) \
    [VR_##name] = {#name, causality, start, positive},
static const VariableInfo variables[NUM_REALS] = {MODEL_VARIABLES(AS_VARIABLE_INFO)};

#define AS_STATE_INFO(state, initial) {VR_##state, VR_##initial},
static const StateInfo states[NUM_STATES] = {MODEL_STATES(AS_STATE_INFO)};

/* More sub-steps than this means h_max is absurdly small for the step: refuse
 * rather than run for hours or overflow the counter. */
#define MAX_SUBSTEPS 1e9

/* Relative slack on h / h_max: 0.07 / 0.01 is 7.000000000000001 in binary, and
 * without the slack ceil() would take 8 sub-steps instead of 7. */
#define SUBSTEP_SLACK 1e-12

/* A master whose time is start + k * h and ours (cp + h per step) differ by a few
 * ulps; anything beyond this is a master that lost track of time. */
#define TIME_TOLERANCE 1e-9

static void load_initial_states(double value[])
{
    size_t i;
    for (i = 0; i < NUM_STATES; i++) value[states[i].vr] = value[states[i].initial_vr];
}

static void load_start_values(double value[])
{
    size_t i;
    for (i = 0; i < NUM_REALS; i++) value[i] = variables[i].start;
    load_initial_states(value);
}

/* Value reference of the first parameter flagged positive that is not > 0, or -1. */
static int first_non_positive(const double value[])
{
    int i;
    for (i = 0; i < NUM_REALS; i++)
        if (variables[i].must_be_positive && !(value[i] > 0.0)) return i;
    return -1;
}

/* ds = d(state)/dt at stage state s; w holds the step's inputs and parameters. */
static void derivatives(double w[], const double s[], double ds[])
{
    double der[NUM_REALS];
    size_t i;
    for (i = 0; i < NUM_STATES; i++) {
        w[states[i].vr] = s[i];
        /* A derivative the model forgets to write then shows up as a non-finite state. */
        der[states[i].vr] = NAN;
    }
    model_derivatives(w, der);
    for (i = 0; i < NUM_STATES; i++) ds[i] = der[states[i].vr];
}

static void rk4_substep(double w[], double s[], double dt)
{
    double k1[NUM_STATES], k2[NUM_STATES], k3[NUM_STATES], k4[NUM_STATES], stage[NUM_STATES];
    size_t i;
    derivatives(w, s, k1);
    for (i = 0; i < NUM_STATES; i++) stage[i] = s[i] + 0.5 * dt * k1[i];
    derivatives(w, stage, k2);
    for (i = 0; i < NUM_STATES; i++) stage[i] = s[i] + 0.5 * dt * k2[i];
    derivatives(w, stage, k3);
    for (i = 0; i < NUM_STATES; i++) stage[i] = s[i] + dt * k3[i];
    derivatives(w, stage, k4);
    for (i = 0; i < NUM_STATES; i++) s[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
}

/* Index of the first non-finite state, or -1. */
static int first_non_finite(const double s[])
{
    int i;
    for (i = 0; i < NUM_STATES; i++)
        if (!isfinite(s[i])) return i;
    return -1;
}

/* Sub-steps N = ceil(h / h_max) of a step h (at least 1); 0 when more than MAX_SUBSTEPS. */
static unsigned long substeps(double h, double h_max)
{
    const double q = h / h_max;
    unsigned long n;
    if (!(q <= MAX_SUBSTEPS)) return 0;
    n = (unsigned long)ceil(q * (1.0 - SUBSTEP_SLACK));
    return n < 1 ? 1 : n;
}

/* What went wrong in a step that produced a non-finite state. */
typedef struct {
    int state;              /* index into states[] */
    double value;           /* its value */
    unsigned long substep;  /* 1-based sub-step where it appeared */
} StepFailure;

/* Advances the states in value[] by n RK4 sub-steps of h / n, inputs held.
 * Returns 0; or 1 with *failure filled in and value[] unchanged, when a state
 * became non-finite (the master may still read the state of the last step). */
static int rk4_step(double value[], double h, unsigned long n, StepFailure *failure)
{
    const double dt = h / (double)n;
    double w[NUM_REALS], s[NUM_STATES];
    unsigned long k;
    size_t i;
    memcpy(w, value, sizeof w);
    for (i = 0; i < NUM_STATES; i++) s[i] = value[states[i].vr];
    for (k = 0; k < n; k++) {
        int bad;
        rk4_substep(w, s, dt);
        bad = first_non_finite(s);
        if (bad >= 0) {
            failure->state = bad;
            failure->value = s[bad];
            failure->substep = k + 1;
            return 1;
        }
    }
    for (i = 0; i < NUM_STATES; i++) value[states[i].vr] = s[i];
    return 0;
}

#endif
