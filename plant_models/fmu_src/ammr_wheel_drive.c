/* One wheel drive of the AMMR base as an FMI 2.0 Co-Simulation FMU.
 *
 * The same model as plant_models/physics/drive.py (drive_step and NativeDrive.step): the
 * motor controller's velocity loop, first order with time constant tau, acceleration limited
 * to a_max; the load torque is compensated by the loop, so it shows in the current:
 *
 *   unsaturated: w1 = w_t + (w0 - w_t) * exp(-h / tau)
 *   saturated:   w1 = w0 +- a_max * h, stopping at w_t
 *   current:     I  = (J * (w1 - w0) / h + load) / nm_per_a      (I = load / nm_per_a if h == 0)
 *
 * One fmi2DoStep of any size h is one step of that exact solution with the inputs held over
 * the step, evaluated in the same order as the Python so that both give the same doubles.
 * Outputs change only in fmi2DoStep (no direct feedthrough). All state is per instance, so
 * any number of instances may live in one process.
 *
 * Value references (see modelDescription.xml): 0 speed_target_rad_s, 1 load_nm,
 * 2 speed_rad_s, 3 current_a, 4 time_constant_s, 5 max_accel_rad_s2, 6 inertia_kg_m2,
 * 7 nm_per_a.
 */

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_GUID "{7d3b2a52-6f0e-4a39-9a3c-2c1e5b8f4d10}"

enum {
    VR_SPEED_TARGET = 0,
    VR_LOAD = 1,
    VR_SPEED = 2,
    VR_CURRENT = 3,
    VR_TAU = 4,
    VR_A_MAX = 5,
    VR_INERTIA = 6,
    VR_NM_PER_A = 7,
    N_VARS = 8
};

/* Parameter defaults: the default robot (firmware_spec/robot.toml [base.drive] and
 * [base.encoder]); tests/test_fmu.py checks that modelDescription.xml's start values match it.
 * The host (plant_models/fmu.py) always sets them from the robot file it runs with. */
static const fmi2Real start_values[N_VARS] = {0.0, 0.0, 0.0, 0.0, 0.04, 80.0, 0.16, 1.8};

typedef enum {
    MODE_INSTANTIATED,
    MODE_INITIALIZATION,
    MODE_STEP,
    MODE_TERMINATED,
    MODE_ERROR
} Mode;

typedef struct {
    fmi2CallbackFunctions cb;
    char *name;
    fmi2Boolean logging_on;
    Mode mode;
    fmi2Real time;
    fmi2Real r[N_VARS];
} Drive;

static void log_msg(const Drive *d, fmi2Status status, const char *category, const char *msg)
{
    if (d->cb.logger != NULL && (d->logging_on || status > fmi2Warning)) {
        d->cb.logger(d->cb.componentEnvironment, d->name, status, category, "%s", msg);
    }
}

static fmi2Status fail(Drive *d, const char *function, const char *what)
{
    char buf[256];
    snprintf(buf, sizeof buf, "%s: %s", function, what);
    log_msg(d, fmi2Error, "logStatusError", buf);
    return fmi2Error;
}

static void reset_values(Drive *d)
{
    memcpy(d->r, start_values, sizeof d->r);
    d->time = 0.0;
    d->mode = MODE_INSTANTIATED;
}

/* drive.py: drive_step */
static fmi2Real drive_step(fmi2Real w, fmi2Real w_target, fmi2Real dt, fmi2Real tau, fmi2Real a_max)
{
    fmi2Real w_exp = w_target + (w - w_target) * exp(-dt / tau);
    fmi2Real step;
    if (fabs(w_exp - w) <= a_max * dt) {
        return w_exp;
    }
    step = a_max * dt;
    if (w_target > w) {
        return (w + step <= w_target) ? w + step : w_target;
    }
    return (w - step >= w_target) ? w - step : w_target;
}

/* ---- inquiry, logging ------------------------------------------------------------------ */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    (void)nCategories;
    (void)categories;
    if (c == NULL) {
        return fmi2Error;
    }
    ((Drive *)c)->logging_on = loggingOn;
    return fmi2OK;
}

/* ---- life cycle ------------------------------------------------------------------------ */

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn)
{
    Drive *d;
    size_t len;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL) {
        return NULL;
    }
    if (instanceName == NULL) {
        instanceName = "ammr_wheel_drive";
    }
    if (fmuType != fmi2CoSimulation || fmuGUID == NULL || strcmp(fmuGUID, MODEL_GUID) != 0) {
        if (functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError",
                              fmuType != fmi2CoSimulation
                                  ? "fmi2Instantiate: only co-simulation is supported"
                                  : "fmi2Instantiate: GUID does not match modelDescription.xml");
        }
        return NULL;
    }
    d = (Drive *)functions->allocateMemory(1, sizeof(Drive));
    if (d == NULL) {
        return NULL;
    }
    len = strlen(instanceName) + 1;
    d->name = (char *)functions->allocateMemory(len, 1);
    if (d->name == NULL) {
        functions->freeMemory(d);
        return NULL;
    }
    memcpy(d->name, instanceName, len);
    d->cb = *functions;
    d->logging_on = loggingOn;
    reset_values(d);
    return d;
}

void fmi2FreeInstance(fmi2Component c)
{
    Drive *d = (Drive *)c;
    fmi2CallbackFreeMemory free_memory;
    if (d == NULL) {
        return;
    }
    free_memory = d->cb.freeMemory;
    free_memory(d->name);
    free_memory(d);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Drive *d = (Drive *)c;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (d == NULL) {
        return fmi2Error;
    }
    if (d->mode != MODE_INSTANTIATED) {
        return fail(d, "fmi2SetupExperiment", "only allowed after fmi2Instantiate or fmi2Reset");
    }
    d->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    Drive *d = (Drive *)c;
    if (d == NULL) {
        return fmi2Error;
    }
    if (d->mode != MODE_INSTANTIATED) {
        return fail(d, "fmi2EnterInitializationMode", "only allowed after fmi2SetupExperiment");
    }
    d->mode = MODE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Drive *d = (Drive *)c;
    const fmi2Real *r;
    if (d == NULL) {
        return fmi2Error;
    }
    r = d->r;
    if (d->mode != MODE_INITIALIZATION) {
        return fail(d, "fmi2ExitInitializationMode", "not in initialization mode");
    }
    if (!(r[VR_TAU] > 0.0) || !(r[VR_A_MAX] > 0.0) || !(r[VR_INERTIA] >= 0.0) ||
        !(r[VR_NM_PER_A] > 0.0)) {
        d->mode = MODE_ERROR;
        return fail(d, "fmi2ExitInitializationMode",
                    "need time_constant_s > 0, max_accel_rad_s2 > 0, inertia_kg_m2 >= 0, "
                    "nm_per_a > 0");
    }
    d->r[VR_SPEED] = 0.0;
    d->r[VR_CURRENT] = 0.0;
    d->mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    Drive *d = (Drive *)c;
    if (d == NULL) {
        return fmi2Error;
    }
    d->mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    Drive *d = (Drive *)c;
    if (d == NULL) {
        return fmi2Error;
    }
    reset_values(d);
    return fmi2OK;
}

/* ---- values ---------------------------------------------------------------------------- */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    Drive *d = (Drive *)c;
    size_t i;
    if (d == NULL) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= N_VARS) {
            return fail(d, "fmi2GetReal", "unknown value reference");
        }
        value[i] = d->r[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    Drive *d = (Drive *)c;
    size_t i;
    if (d == NULL) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        fmi2ValueReference v = vr[i];
        if (v >= N_VARS) {
            return fail(d, "fmi2SetReal", "unknown value reference");
        }
        if (v == VR_SPEED || v == VR_CURRENT) {
            return fail(d, "fmi2SetReal", "speed_rad_s and current_a are outputs");
        }
        if (v >= VR_TAU && d->mode != MODE_INSTANTIATED && d->mode != MODE_INITIALIZATION) {
            return fail(d, "fmi2SetReal", "parameters are fixed after initialization");
        }
        d->r[v] = value[i];
    }
    return fmi2OK;
}

/* No Integer, Boolean or String variables: any value reference is unknown. */
#define NO_VARIABLES(fn, T)                                                                    \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, T value[])       \
    {                                                                                          \
        (void)vr;                                                                              \
        (void)value;                                                                           \
        if (c == NULL) {                                                                       \
            return fmi2Error;                                                                  \
        }                                                                                      \
        return nvr == 0 ? fmi2OK : fail((Drive *)c, #fn, "unknown value reference");          \
    }

NO_VARIABLES(fmi2GetInteger, fmi2Integer)
NO_VARIABLES(fmi2GetBoolean, fmi2Boolean)
NO_VARIABLES(fmi2GetString, fmi2String)
NO_VARIABLES(fmi2SetInteger, const fmi2Integer)
NO_VARIABLES(fmi2SetBoolean, const fmi2Boolean)
NO_VARIABLES(fmi2SetString, const fmi2String)

/* ---- unsupported capabilities (all declared false in modelDescription.xml) ------------ */

#define UNSUPPORTED(c, fn) ((c) == NULL ? fmi2Error : fail((Drive *)(c), fn, "not supported"))

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void)s;
    return UNSUPPORTED(c, "fmi2GetFMUstate");
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s)
{
    (void)s;
    return UNSUPPORTED(c, "fmi2SetFMUstate");
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void)s;
    return UNSUPPORTED(c, "fmi2FreeFMUstate");
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size)
{
    (void)s;
    (void)size;
    return UNSUPPORTED(c, "fmi2SerializedFMUstateSize");
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size)
{
    (void)s;
    (void)b;
    (void)size;
    return UNSUPPORTED(c, "fmi2SerializeFMUstate");
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t size,
                                   fmi2FMUstate *s)
{
    (void)b;
    (void)size;
    (void)s;
    return UNSUPPORTED(c, "fmi2DeSerializeFMUstate");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown[],
                                        size_t nUnknown, const fmi2ValueReference vKnown[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[])
{
    (void)vUnknown;
    (void)nUnknown;
    (void)vKnown;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return UNSUPPORTED(c, "fmi2GetDirectionalDerivative");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return UNSUPPORTED(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return UNSUPPORTED(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    return UNSUPPORTED(c, "fmi2CancelStep");
}

/* ---- stepping -------------------------------------------------------------------------- */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Drive *d = (Drive *)c;
    fmi2Real *r;
    fmi2Real h = communicationStepSize;
    fmi2Real w0;
    fmi2Real w1;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (d == NULL) {
        return fmi2Error;
    }
    if (d->mode != MODE_STEP) {
        return fail(d, "fmi2DoStep", "not initialized (or terminated)");
    }
    if (!(h >= 0.0)) {
        return fail(d, "fmi2DoStep", "communicationStepSize must be >= 0");
    }
    r = d->r;
    w0 = r[VR_SPEED];
    w1 = drive_step(w0, r[VR_SPEED_TARGET], h, r[VR_TAU], r[VR_A_MAX]);
    r[VR_SPEED] = w1;
    if (h > 0.0) {
        r[VR_CURRENT] = (r[VR_INERTIA] * (w1 - w0) / h + r[VR_LOAD]) / r[VR_NM_PER_A];
    } else {
        r[VR_CURRENT] = r[VR_LOAD] / r[VR_NM_PER_A];
    }
    d->time = currentCommunicationPoint + h;
    return fmi2OK;
}

/* ---- status ---------------------------------------------------------------------------- */

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)s;
    (void)value;
    return c == NULL ? fmi2Error : fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    if (c == NULL) {
        return fmi2Error;
    }
    if (s == fmi2LastSuccessfulTime) {
        *value = ((Drive *)c)->time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)s;
    (void)value;
    return c == NULL ? fmi2Error : fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    if (c == NULL) {
        return fmi2Error;
    }
    if (s == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)s;
    (void)value;
    return c == NULL ? fmi2Error : fmi2Discard;
}
