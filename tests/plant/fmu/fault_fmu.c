/* Test FMU (FMI 2.0 co-simulation): an engine on a speed dyno with first-order speed and
 * torque responses, and an injected fault: a communication step with the torque demand
 * above fail_torque_nm returns fmi2Error (fail_mode 0), fmi2Fatal (1) or never returns in
 * reasonable time (2: sleeps hang_s). Built by tests/plant/fmu/fault_fmu.py with gcc.
 *
 * Value references: 0 speed_demand_rpm, 1 torque_demand_nm, 2 soi_deg_cmd (inputs);
 * 3 speed_rpm, 4 torque_nm, 5 soi_deg, 6 nox_g_h, 7 fuel_kg_h (outputs);
 * 8 fail_torque_nm, 9 fail_mode, 10 hang_s (parameters).
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi2Functions.h"

#define NV 11
#ifndef FAIL_MODE
#define FAIL_MODE 0
#endif
#ifndef HANG_S
#define HANG_S 6
#endif

typedef struct {
    double v[NV];
    double t;
    const fmi2CallbackFunctions *cb;
    char name[64];
} Inst;

static void outputs(Inst *s) {
    double n = s->v[3], m = s->v[4], soi = s->v[2];
    s->v[5] = soi;
    s->v[6] = 1e-4 * fmax(m, 0.0) * n * (1.0 + 0.08 * soi) + 5.0;        /* NOx, g/h */
    s->v[7] = 2.2e-6 * fmax(m, 0.0) * n * 60.0 / 1000.0 * 3.6 + 0.8;     /* fuel, kg/h */
}

static void logmsg(Inst *s, fmi2Status st, const char *msg) {
    if (s->cb && s->cb->logger)
        s->cb->logger(s->cb->componentEnvironment, s->name, st, "logError", msg);
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid,
                              fmi2String location, const fmi2CallbackFunctions *cb,
                              fmi2Boolean visible, fmi2Boolean logging) {
    if (type != fmi2CoSimulation) return NULL;
    Inst *s = calloc(1, sizeof(Inst));
    if (!s) return NULL;
    s->cb = cb;
    strncpy(s->name, name ? name : "fault", sizeof(s->name) - 1);
    s->v[0] = 1500.0; s->v[1] = 0.0; s->v[2] = 4.0;
    s->v[3] = 800.0; s->v[4] = 0.0;
    s->v[8] = 80.0; s->v[9] = FAIL_MODE; s->v[10] = HANG_S;
    outputs(s);
    return s;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol,
                               fmi2Real t0, fmi2Boolean stopDef, fmi2Real stop) {
    ((Inst *)c)->t = t0;
    return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    outputs((Inst *)c);
    return fmi2OK;
}
fmi2Status fmi2Terminate(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { return fmi2Error; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Inst *s = c;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= NV) return fmi2Error;
        v[i] = s->v[vr[i]];
    }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                       const fmi2Real v[]) {
    Inst *s = c;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= NV || (vr[i] >= 3 && vr[i] <= 7)) return fmi2Error;
        s->v[vr[i]] = v[i];
    }
    return fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSet) {
    Inst *s = c;
    if (s->v[1] > s->v[8]) {
        if (s->v[9] >= 1.5) {
            struct timespec ts = {(time_t)s->v[10], 0};
            nanosleep(&ts, NULL);
        }
        logmsg(s, s->v[9] >= 0.5 && s->v[9] < 1.5 ? fmi2Fatal : fmi2Error,
               "injected fault: torque demand above fail_torque_nm");
        return s->v[9] >= 0.5 && s->v[9] < 1.5 ? fmi2Fatal : fmi2Error;
    }
    double a = 1.0 - exp(-h / 0.2);
    s->v[3] += a * (s->v[0] - s->v[3]);
    s->v[4] += a * (s->v[1] - s->v[4]);
    s->t = t + h;
    outputs(s);
    return fmi2OK;
}

/* the rest of the FMI 2.0 API: not used by this model */
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) { return fmi2Error; }
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) { return fmi2Error; }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) { return fmi2Error; }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) { return fmi2Error; }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) { return fmi2Error; }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) { return fmi2Error; }
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *st) { return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate st) { return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *st) { return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate st, size_t *n) { return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate st, fmi2Byte b[], size_t n) { return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *st) { return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]) { return fmi2Error; }
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]) { return fmi2Error; }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]) { return fmi2Error; }
fmi2Status fmi2CancelStep(fmi2Component c) { return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) { return fmi2Discard; }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) { return fmi2Discard; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { return fmi2Discard; }
