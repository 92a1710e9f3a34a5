/* The arithmetic of the 1 kHz cycle, compiled (rus_service.control._kernel): no Python objects and no
 * allocation inside. Callers: CartesianImpedanceController.torque (impedance.py), SafetySupervisor.guard_torque
 * (safety.py) and ControlCore.cycle (core.py). tests/test_fast_paths.py checks each function against a
 * numpy formula, and log3 against pinocchio's.
 *
 * Every argument is a C-contiguous float64 buffer of a fixed length (checked: a wrong one raises
 * ValueError and writes nothing). Matrices are row-major, as numpy lays them out.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define N_JOINTS 7
#define PI 3.14159265358979323846

/* Layout of the impedance parameter vector (kernel.py builds it; keep the two in step). */
enum {
    P_STIFFNESS = 0,      /* 6: x y z (N/m), rx ry rz (Nm/rad), tool frame */
    P_DAMPING = 6,        /* 6: Ns/m, Nms/rad */
    P_WRENCH_FF = 12,     /* 6: N, Nm */
    P_K_NULL = 18,        /* null-space stiffness, Nm/rad */
    P_MAX_POS_ERR = 19,   /* m */
    P_MAX_ROT_ERR = 20,   /* rad */
    P_TARGET_P = 21,      /* 3: target position, base frame, m */
    P_TARGET_R = 24,      /* 9: target rotation R_base_tool_d, row-major */
    P_Q_POSTURE = 33,     /* 7: rad */
    P_D_NULL = 40,        /* 7: null-space damping per joint, Nms/rad */
    P_LAMBDA = 47,        /* damping of the pseudo-inverse */
    P_LEN = 48
};

typedef struct {
    Py_buffer view;
    int held;
} Arg;

/* Take args[i] as `n` float64 values (writable if asked); on failure set ValueError naming it. */
static double *take(PyObject *obj, Arg *arg, Py_ssize_t n, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &arg->view, flags) != 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "%s must be a %scontiguous float64 array of %zd values", name,
                     writable ? "writable " : "", n);
        return NULL;
    }
    arg->held = 1;
    if (arg->view.itemsize != 8 || arg->view.format == NULL || strcmp(arg->view.format, "d") != 0
        || arg->view.len != n * 8) {
        PyErr_Format(PyExc_ValueError, "%s must be a contiguous float64 array of %zd values", name, n);
        return NULL;
    }
    return (double *)arg->view.buf;
}

static void release(Arg *args, int count)
{
    for (int i = 0; i < count; ++i)
        if (args[i].held)
            PyBuffer_Release(&args[i].view);
}

static int check_count(Py_ssize_t nargs, Py_ssize_t expected, const char *function)
{
    if (nargs != expected) {
        PyErr_Format(PyExc_TypeError, "%s takes %zd arguments (%zd given)", function, expected, nargs);
        return 0;
    }
    return 1;
}

/* log3 of a rotation (row-major 3x3): the rotation vector w with exp(w^) = R, |w| in [0, pi]. */
static void log3(const double *R, double *w)
{
    double c = 0.5 * (R[0] + R[4] + R[8] - 1.0);
    c = c > 1.0 ? 1.0 : (c < -1.0 ? -1.0 : c);
    double ax = R[7] - R[5], ay = R[2] - R[6], az = R[3] - R[1];   /* 2 sin(theta) axis */
    /* atan2, not acos: acos loses half the digits near 0 and near pi */
    double theta = atan2(0.5 * sqrt(ax * ax + ay * ay + az * az), c);
    if (theta < 1e-4) {                                            /* theta / (2 sin theta) ~ 1/2 (1 + theta^2/6) */
        double k = 0.5 * (1.0 + theta * theta / 6.0);
        w[0] = k * ax; w[1] = k * ay; w[2] = k * az;
        return;
    }
    if (theta < PI - 1e-3) {
        double k = theta / (2.0 * sin(theta));
        w[0] = k * ax; w[1] = k * ay; w[2] = k * az;
        return;
    }
    /* near pi: the axis from the symmetric part, R + R^T = 2 cos I + 2 (1 - cos) a a^T; its largest
     * diagonal entry fixes the axis up to sign, and the antisymmetric part's sign picks it */
    double d = 1.0 - c, a[3];
    int i = (R[0] >= R[4] && R[0] >= R[8]) ? 0 : (R[4] >= R[8] ? 1 : 2);
    double aii = sqrt(fmax((R[4 * i] - c) / d, 0.0));
    a[i] = aii;
    for (int j = 0; j < 3; ++j)
        if (j != i)
            a[j] = (R[3 * i + j] + R[3 * j + i]) / (2.0 * d * aii);
    double s = a[0] * ax + a[1] * ay + a[2] * az;
    if (s < 0.0) { a[0] = -a[0]; a[1] = -a[1]; a[2] = -a[2]; }
    double n = sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
    w[0] = theta * a[0] / n; w[1] = theta * a[1] / n; w[2] = theta * a[2] / n;
}

static void clip_norm3(double *v, double limit)
{
    double n = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    if (n > limit) {
        double s = limit / n;
        v[0] *= s; v[1] *= s; v[2] *= s;
    }
}

/* Solve A x = b for a symmetric positive definite 6x6 A (Cholesky, A untouched). Returns 0, or the
 * 1-based index of the first non-positive pivot (LAPACK's dposv convention). */
static int cholesky_solve6(const double *A, const double *b, double *x)
{
    double L[36] = {0};
    for (int j = 0; j < 6; ++j) {
        double s = A[6 * j + j];
        for (int k = 0; k < j; ++k)
            s -= L[6 * j + k] * L[6 * j + k];
        if (!(s > 0.0))
            return j + 1;
        double ljj = sqrt(s);
        L[6 * j + j] = ljj;
        for (int i = j + 1; i < 6; ++i) {
            double t = A[6 * i + j];
            for (int k = 0; k < j; ++k)
                t -= L[6 * i + k] * L[6 * j + k];
            L[6 * i + j] = t / ljj;
        }
    }
    double y[6];
    for (int i = 0; i < 6; ++i) {
        double t = b[i];
        for (int k = 0; k < i; ++k)
            t -= L[6 * i + k] * y[k];
        y[i] = t / L[6 * i + i];
    }
    for (int i = 5; i >= 0; --i) {
        double t = y[i];
        for (int k = i + 1; k < 6; ++k)
            t -= L[6 * k + i] * x[k];
        x[i] = t / L[6 * i + i];
    }
    return 0;
}

/* impedance_torque(params, q, dq, T_base_tool, jac, twist, coriolis, tau_out, wrench_tool_out) -> info */
static PyObject *impedance_torque(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    Arg a[9] = {{{0}}};
    PyObject *result = NULL;
    if (!check_count(nargs, 9, "impedance_torque"))
        return NULL;
    const double *p = take(args[0], &a[0], P_LEN, 0, "params");
    const double *q = p ? take(args[1], &a[1], N_JOINTS, 0, "q") : NULL;
    const double *dq = q ? take(args[2], &a[2], N_JOINTS, 0, "dq") : NULL;
    const double *T = dq ? take(args[3], &a[3], 16, 0, "T_base_tool") : NULL;
    const double *J = T ? take(args[4], &a[4], 6 * N_JOINTS, 0, "jac") : NULL;
    const double *twist = J ? take(args[5], &a[5], 6, 0, "twist") : NULL;
    const double *cor = twist ? take(args[6], &a[6], N_JOINTS, 0, "coriolis") : NULL;
    double *tau = cor ? take(args[7], &a[7], N_JOINTS, 1, "tau_out") : NULL;
    double *wrench_tool = tau ? take(args[8], &a[8], 6, 1, "wrench_tool_out") : NULL;
    if (wrench_tool == NULL)
        goto done;

    /* rotation R = T[:3, :3]; position error and twist into tool axes: R^T u */
    double R[9] = {T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]};
    double u[3] = {p[P_TARGET_P] - T[3], p[P_TARGET_P + 1] - T[7], p[P_TARGET_P + 2] - T[11]};
    double e[6], v[6];
    for (int i = 0; i < 3; ++i) {
        e[i] = R[i] * u[0] + R[3 + i] * u[1] + R[6 + i] * u[2];
        v[i] = R[i] * twist[0] + R[3 + i] * twist[1] + R[6 + i] * twist[2];
        v[3 + i] = R[i] * twist[3] + R[3 + i] * twist[4] + R[6 + i] * twist[5];
    }
    clip_norm3(e, p[P_MAX_POS_ERR]);
    /* rotation error: log3(R^T R_d) */
    double E[9];
    const double *Rd = p + P_TARGET_R;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            E[3 * i + j] = R[i] * Rd[j] + R[3 + i] * Rd[3 + j] + R[6 + i] * Rd[6 + j];
    log3(E, e + 3);
    clip_norm3(e + 3, p[P_MAX_ROT_ERR]);
    /* the task wrench in tool axes, then in base axes: [R f; R m] */
    double wb[6];
    for (int i = 0; i < 6; ++i)
        wrench_tool[i] = p[P_STIFFNESS + i] * e[i] - p[P_DAMPING + i] * v[i] + p[P_WRENCH_FF + i];
    for (int i = 0; i < 3; ++i) {
        wb[i] = R[3 * i] * wrench_tool[0] + R[3 * i + 1] * wrench_tool[1] + R[3 * i + 2] * wrench_tool[2];
        wb[3 + i] = R[3 * i] * wrench_tool[3] + R[3 * i + 1] * wrench_tool[4] + R[3 * i + 2] * wrench_tool[5];
    }
    /* null-space posture: N^T tau_p = tau_p - J^T (J J^T + lambda I)^-1 J tau_p */
    double tau_p[N_JOINTS], A[36], b[6], x[6];
    for (int j = 0; j < N_JOINTS; ++j)
        tau_p[j] = p[P_K_NULL] * (p[P_Q_POSTURE + j] - q[j]) - p[P_D_NULL + j] * dq[j];
    for (int i = 0; i < 6; ++i) {
        double t = 0.0;
        for (int j = 0; j < N_JOINTS; ++j)
            t += J[N_JOINTS * i + j] * tau_p[j];
        b[i] = t;
        for (int k = 0; k <= i; ++k) {
            double s = 0.0;
            for (int j = 0; j < N_JOINTS; ++j)
                s += J[N_JOINTS * i + j] * J[N_JOINTS * k + j];
            A[6 * i + k] = A[6 * k + i] = s;
        }
        A[6 * i + i] += p[P_LAMBDA];
    }
    int info = cholesky_solve6(A, b, x);
    if (info == 0) {
        for (int i = 0; i < 6; ++i)
            wb[i] -= x[i];
        for (int j = 0; j < N_JOINTS; ++j) {
            double t = 0.0;
            for (int i = 0; i < 6; ++i)
                t += J[N_JOINTS * i + j] * wb[i];
            tau[j] = t + tau_p[j] + cor[j];
        }
    }
    result = PyLong_FromLong(info);
done:
    release(a, 9);
    return result;
}

/* guard_torque(tau, limits, prev, has_prev, out): out = tau clamped to +-tau_max, then to prev +- dtau_max;
 * a non-finite tau is replaced by prev (or zeros before the first command). limits = tau_max (7),
 * dtau_max (7), Nm and Nm per cycle. Returns True when tau was finite. */
static PyObject *guard_torque(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    Arg a[4] = {{{0}}};
    PyObject *result = NULL;
    if (!check_count(nargs, 5, "guard_torque"))
        return NULL;
    int has_prev = PyObject_IsTrue(args[3]);
    if (has_prev < 0)
        return NULL;
    const double *tau = take(args[0], &a[0], N_JOINTS, 0, "tau");
    const double *lim = tau ? take(args[1], &a[1], 2 * N_JOINTS, 0, "limits") : NULL;
    const double *prev = lim ? take(args[2], &a[2], N_JOINTS, 0, "prev") : NULL;
    double *out = prev ? take(args[4], &a[3], N_JOINTS, 1, "out") : NULL;
    if (out == NULL)
        goto done;
    int finite = 1;
    for (int j = 0; j < N_JOINTS; ++j)
        finite &= isfinite(tau[j]) ? 1 : 0;
    for (int j = 0; j < N_JOINTS; ++j) {
        double t = finite ? tau[j] : (has_prev ? prev[j] : 0.0);
        double hi = lim[j], lo = -lim[j];
        t = t < lo ? lo : (t > hi ? hi : t);
        if (has_prev) {
            double d = lim[N_JOINTS + j];
            t = t < prev[j] - d ? prev[j] - d : t;
            t = t > prev[j] + d ? prev[j] + d : t;
        }
        out[j] = t;
    }
    result = PyBool_FromLong(finite);
done:
    release(a, 4);
    return result;
}

/* filter_velocity(q, q_prev, dq, alpha, dt_s): dq += alpha ((q - q_prev) / dt_s - dq), then q_prev = q,
 * both in place (rad, rad/s; a first-order low-pass on the finite difference). */
static PyObject *filter_velocity(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    Arg a[3] = {{{0}}};
    PyObject *result = NULL;
    if (!check_count(nargs, 5, "filter_velocity"))
        return NULL;
    double alpha = PyFloat_AsDouble(args[3]);
    double dt = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred())
        return NULL;
    if (!(dt > 0.0) || !(alpha >= 0.0 && alpha <= 1.0)) {
        PyErr_Format(PyExc_ValueError, "filter_velocity: need dt_s > 0 and alpha in [0, 1], got %g and %g",
                     dt, alpha);
        return NULL;
    }
    const double *q = take(args[0], &a[0], N_JOINTS, 0, "q");
    double *q_prev = q ? take(args[1], &a[1], N_JOINTS, 1, "q_prev") : NULL;
    double *dq = q_prev ? take(args[2], &a[2], N_JOINTS, 1, "dq") : NULL;
    if (dq == NULL)
        goto done;
    for (int j = 0; j < N_JOINTS; ++j) {
        dq[j] += alpha * ((q[j] - q_prev[j]) / dt - dq[j]);
        q_prev[j] = q[j];
    }
    result = Py_NewRef(Py_None);
done:
    release(a, 3);
    return result;
}

static PyMethodDef methods[] = {
    {"impedance_torque", (PyCFunction)(void (*)(void))impedance_torque, METH_FASTCALL,
     "impedance_torque(params, q, dq, T_base_tool, jac, twist, coriolis, tau_out, wrench_tool_out) -> info"},
    {"guard_torque", (PyCFunction)(void (*)(void))guard_torque, METH_FASTCALL,
     "guard_torque(tau, limits, prev, has_prev, out) -> tau_was_finite"},
    {"filter_velocity", (PyCFunction)(void (*)(void))filter_velocity, METH_FASTCALL,
     "filter_velocity(q, q_prev, dq, alpha, dt_s) -> None"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernel", NULL, -1, methods};

PyMODINIT_FUNC PyInit__kernel(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    /* the parameter layout, so that the Python side builds the vector from these and nothing else */
    if (PyModule_AddIntConstant(m, "P_STIFFNESS", P_STIFFNESS) || PyModule_AddIntConstant(m, "P_TARGET_P", P_TARGET_P)
        || PyModule_AddIntConstant(m, "P_TARGET_R", P_TARGET_R) || PyModule_AddIntConstant(m, "P_Q_POSTURE", P_Q_POSTURE)
        || PyModule_AddIntConstant(m, "P_D_NULL", P_D_NULL) || PyModule_AddIntConstant(m, "P_LAMBDA", P_LAMBDA)
        || PyModule_AddIntConstant(m, "P_LEN", P_LEN)) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
