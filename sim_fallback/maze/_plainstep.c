/* Plain tick-by-tick stepping of the tactile maze robot, compiled.
 *
 * This is run_controller(..., shortcuts=False) of sim.py written in C, op for
 * op: the same grid look-ups, the same float operations in the same order
 * (built with -ffp-contract=off so no multiply-add is fused), cos/sin from the
 * same libm CPython's math module calls.  It therefore gives the very same
 * doubles as the Python plain loop; tests/test_maze_sim.py checks end poses
 * and tail-wheel travel for equality, not closeness.
 *
 * Why it exists: a wall-following controller touches a wall most of the
 * time, so the Python speed-ups (clearance budgets, jumps) rarely apply and a
 * trial costs ~50 ms in CPython.  Plain stepping here costs a few ms, and is
 * the simpler model, so nothing is lost by skipping the speed-ups.
 *
 * Interface (all buffers C-contiguous, built by sim.py's _compiled_plain_run):
 *   run(cells: float64[W*H], points: float64[2*n_points], ints: int32[...],
 *       reals: float64[...], state: float64[STATE_LEN] (written), until_tick)
 * ints  = offsets[N_GROUPS+1] (into points, in points), rows[10*4]
 *         (left drive, left hold ticks, right drive, right hold ticks),
 *         classify[64], antennas_matter[4], W, H
 * reals = gx0, gy0, ih, dt, threshold[N_GROUPS], antenna_dir[2*2], motion[9*7]
 *         (v, omega, dx, dy, dtheta, |v| dt, |omega| dt) per drive code dl*3+dr
 * state = x, y, th, tail_cm, path_cm, collisions, stalled_ticks, tick, tl, tr,
 *         dl, dr, state, stalled, state_ticks[10]
 * It steps until tick == until_tick and writes state back, so the caller can
 * report progress between calls.  Returns None; raises IndexError if the body
 * ever samples outside the grid (the world's margin makes that impossible,
 * but C must not read out of bounds where Python would wrap around).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define N_OUTLINE 9
#define N_GROUPS 11
#define BUMPER_LEFT 0
#define BUMPER_CENTRE 1
#define BUMPER_RIGHT 2
#define ANTENNA_LEFT 9
#define STATE_LEN 24
#define INTS_LEN (N_GROUPS + 1 + 40 + 64 + 4 + 2)
#define REALS_LEN (4 + N_GROUPS + 4 + 63)

typedef struct {
    const double *cells;
    Py_ssize_t w, h;
    const double *points;
    const int *offsets;
    double gx0, gy0, ih;
    /* A body centre (in grid units) inside [safe_lo, safe_x] x [safe_lo, safe_y]
     * puts every sample point well inside the grid, so group_min can skip the
     * per-point check there: one test per group instead of one per point. */
    double safe_lo, safe_x, safe_y;
    int out_of_grid;
} Grid;

static inline double cell_at(Grid *g, double fx, double fy, Py_ssize_t *ix_out, Py_ssize_t *iy_out) {
    /* Range-check the double before casting (a cast of NaN or of a huge value
     * is undefined).  Inside [1, w-1) the cast truncates toward zero, as
     * Python's int() does, and leaves ix in [1, w-2], so the antenna's
     * gradient reads at ix +- 1 stay inside the grid too. */
    if (!(fx >= 1.0 && fx < (double)(g->w - 1) && fy >= 1.0 && fy < (double)(g->h - 1))) {
        g->out_of_grid = 1;
        if (ix_out) { *ix_out = 1; *iy_out = 1; }
        return -INFINITY;
    }
    Py_ssize_t ix = (Py_ssize_t)fx, iy = (Py_ssize_t)fy;
    if (ix_out) { *ix_out = ix; *iy_out = iy; }
    return g->cells[iy * g->w + ix];
}

/* min over a group's points, first minimum's index in *arg (as list.index). */
static double group_min(Grid *g, int group, double xb, double yb, double c, double s, int *arg) {
    double m = INFINITY;
    int best = -1;
    if (xb >= g->safe_lo && xb <= g->safe_x && yb >= g->safe_lo && yb <= g->safe_y) {
        for (int i = g->offsets[group]; i < g->offsets[group + 1]; i++) {
            double px = g->points[2 * i], py = g->points[2 * i + 1];
            /* the same expressions as cell_at's callers: the same doubles */
            Py_ssize_t ix = (Py_ssize_t)(xb + c * px - s * py), iy = (Py_ssize_t)(yb + s * px + c * py);
            double v = g->cells[iy * g->w + ix];
            if (best < 0 || v < m) { m = v; best = i; }
        }
    } else {
        for (int i = g->offsets[group]; i < g->offsets[group + 1]; i++) {
            double px = g->points[2 * i], py = g->points[2 * i + 1];
            double v = cell_at(g, xb + c * px - s * py, yb + s * px + c * py, NULL, NULL);
            if (best < 0 || v < m) { m = v; best = i; }
        }
    }
    if (arg) *arg = best;
    return m;
}

/* 0 no contact, 1 bent to the robot's left (CCW), 2 to its right: as sim.py. */
static int antenna_bend(Grid *g, int k, double xb, double yb, double c, double s,
                        const double *threshold, const double *antenna_dir) {
    int group = ANTENNA_LEFT + k, arg;
    double m = group_min(g, group, xb, yb, c, s, &arg);
    if (m >= threshold[group]) return 0;
    double px = g->points[2 * arg], py = g->points[2 * arg + 1];
    Py_ssize_t ix, iy;
    cell_at(g, xb + c * px - s * py, yb + s * px + c * py, &ix, &iy);
    if (g->out_of_grid) return 0;
    const double *cells = g->cells;
    Py_ssize_t w = g->w;
    double ngx = cells[iy * w + ix + 1] - cells[iy * w + ix - 1];
    double ngy = cells[(iy + 1) * w + ix] - cells[(iy - 1) * w + ix];
    double ux = antenna_dir[2 * k], uy = antenna_dir[2 * k + 1];
    double wx = c * ux - s * uy, wy = s * ux + c * uy;
    return (wx * ngy - wy * ngx >= 0) ? 1 : 2;
}

static PyObject *run(PyObject *self, PyObject *args) {
    Py_buffer cells_b, points_b, ints_b, reals_b, state_b;
    Py_ssize_t until_tick;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*n", &cells_b, &points_b, &ints_b, &reals_b, &state_b, &until_tick))
        return NULL;
    PyObject *result = NULL;
    if (ints_b.len != (Py_ssize_t)(INTS_LEN * sizeof(int)) || reals_b.len != (Py_ssize_t)(REALS_LEN * sizeof(double)) ||
        state_b.len != (Py_ssize_t)(STATE_LEN * sizeof(double))) {
        PyErr_SetString(PyExc_ValueError, "_plainstep.run: table sizes do not match this build");
        goto done;
    }
    const int *ints = (const int *)ints_b.buf;
    const double *reals = (const double *)reals_b.buf;
    Grid g;
    g.cells = (const double *)cells_b.buf;
    g.points = (const double *)points_b.buf;
    g.offsets = ints;
    const int *rows = ints + N_GROUPS + 1;
    const int *classify = rows + 40;
    const int *antennas_matter = classify + 64;
    g.w = ints[N_GROUPS + 1 + 40 + 64 + 4];
    g.h = ints[N_GROUPS + 1 + 40 + 64 + 5];
    if (g.w * g.h * (Py_ssize_t)sizeof(double) != cells_b.len ||
        g.offsets[N_GROUPS] * 2 * (Py_ssize_t)sizeof(double) != points_b.len) {
        PyErr_SetString(PyExc_ValueError, "_plainstep.run: grid or point buffer has the wrong size");
        goto done;
    }
    /* Every value used as an index is checked here, so no table or state,
     * however wrong, makes the loop read or write outside its buffers. */
    const char *bad = NULL;
    if (g.w < 3 || g.h < 3) bad = "grid smaller than 3 x 3";
    for (int i = 0; !bad && i < N_GROUPS; i++)
        if (g.offsets[i] < 0 || g.offsets[i + 1] <= g.offsets[i]) bad = "group offsets not strictly increasing from 0";
    for (int i = 0; !bad && i < 10; i++)
        if (rows[4 * i] < 0 || rows[4 * i] > 2 || rows[4 * i + 2] < 0 || rows[4 * i + 2] > 2 || rows[4 * i + 1] < 1 || rows[4 * i + 3] < 1)
            bad = "a row has a drive code outside 0..2 or a hold under 1 tick";
    for (int i = 0; !bad && i < 64; i++)
        if (classify[i] < 0 || classify[i] > 9) bad = "a sensor state outside 0..9";
    for (int i = 0; !bad && i < N_GROUPS; i++)
        if (!isfinite(reals[4 + i])) bad = "a threshold is not finite";
    {
        const double *st0 = (const double *)state_b.buf;
        if (!bad && !(st0[10] >= 0 && st0[10] <= 2 && st0[11] >= 0 && st0[11] <= 2 && st0[12] >= 0 && st0[12] <= 9))
            bad = "state: drive code outside 0..2 or sensor state outside 0..9";
        if (!bad && !(st0[7] >= 0 && st0[8] >= 0 && st0[9] >= 0 && st0[7] < 1e15 && st0[8] < 1e15 && st0[9] < 1e15))
            bad = "state: tick or hold counter negative or not a count";
    }
    if (bad) {
        PyErr_Format(PyExc_ValueError, "_plainstep.run: %s", bad);
        goto done;
    }
    /* |c px - s py| <= |px| + |py| for |c|, |s| <= 1; 2 cells to spare on each side.
     * A NaN or infinite point makes every comparison false: always checked. */
    double reach = 0.0;
    for (Py_ssize_t i = 0; i < 2 * (Py_ssize_t)g.offsets[N_GROUPS]; i += 2) {
        double r = fabs(g.points[i]) + fabs(g.points[i + 1]);
        reach = (r > reach || r != r) ? r : reach;
    }
    g.safe_lo = reach + 2.0;
    g.safe_x = (double)(g.w - 2) - reach - 2.0;
    g.safe_y = (double)(g.h - 2) - reach - 2.0;
    g.gx0 = reals[0];
    g.gy0 = reals[1];
    g.ih = reals[2];
    g.out_of_grid = 0;
    const double dt = reals[3];
    const double *threshold = reals + 4;
    const double *antenna_dir = threshold + N_GROUPS;
    const double *motion = antenna_dir + 4;

    double *st = (double *)state_b.buf;
    double x = st[0], y = st[1], th = st[2], tail_cm = st[3], path_cm = st[4];
    long collisions = (long)st[5], stalled_ticks = (long)st[6], tick = (long)st[7];
    long tl = (long)st[8], tr = (long)st[9];
    int dl = (int)st[10], dr = (int)st[11], state = (int)st[12], stalled = (int)st[13];
    long state_ticks[10];
    for (int i = 0; i < 10; i++) state_ticks[i] = (long)st[14 + i];
    double c = cos(th), s = sin(th);

    Py_BEGIN_ALLOW_THREADS
    while (tick < until_tick && !g.out_of_grid) {
        if (tl == 0 || tr == 0) {
            double xb = (x - g.gx0) * g.ih, yb = (y - g.gy0) * g.ih;
            int centre = group_min(&g, BUMPER_CENTRE, xb, yb, c, s, NULL) < threshold[BUMPER_CENTRE];
            int left_b = centre || group_min(&g, BUMPER_LEFT, xb, yb, c, s, NULL) < threshold[BUMPER_LEFT];
            int right_b = centre || group_min(&g, BUMPER_RIGHT, xb, yb, c, s, NULL) < threshold[BUMPER_RIGHT];
            int bits = left_b | right_b << 1;
            if (antennas_matter[bits]) {
                int left = antenna_bend(&g, 0, xb, yb, c, s, threshold, antenna_dir);
                int right = antenna_bend(&g, 1, xb, yb, c, s, threshold, antenna_dir);
                bits |= (left == 2) << 2 | (left == 1) << 3 | (right == 1) << 4 | (right == 2) << 5;
            }
            state = classify[bits];
            const int *row = rows + 4 * state;
            if (tl == 0) { dl = row[0]; tl = row[1]; }
            if (tr == 0) { dr = row[2]; tr = row[3]; }
        }
        const double *mo = motion + 7 * (dl * 3 + dr);
        double v = mo[0], mdx = mo[2], mdy = mo[3], mdth = mo[4], mlin = mo[5];
        double nx = x + c * mdx - s * mdy;
        double ny = y + s * mdx + c * mdy;
        double nth = th + mdth;
        double nc = cos(nth), ns = sin(nth);
        double xb = (nx - g.gx0) * g.ih, yb = (ny - g.gy0) * g.ih;
        int blocked = 0;
        for (int group = 0; group < N_OUTLINE; group++) {
            if (group_min(&g, group, xb, yb, nc, ns, NULL) < 0.0) { blocked = 1; break; }
        }
        if (!blocked) {
            x = nx; y = ny; th = nth; c = nc; s = ns;
            tail_cm += v * dt; /* the tail wheel rolls with the longitudinal speed only */
            path_cm += mlin;
            stalled = 0;
        } else {
            if (!stalled) collisions += 1;
            stalled = 1;
            stalled_ticks += 1;
        }
        tl -= 1;
        tr -= 1;
        tick += 1;
        state_ticks[state] += 1;
    }
    Py_END_ALLOW_THREADS

    if (g.out_of_grid) {
        PyErr_SetString(PyExc_IndexError, "_plainstep.run: the robot sampled outside the world's grid");
        goto done;
    }
    st[0] = x; st[1] = y; st[2] = th; st[3] = tail_cm; st[4] = path_cm;
    st[5] = (double)collisions; st[6] = (double)stalled_ticks; st[7] = (double)tick;
    st[8] = (double)tl; st[9] = (double)tr; st[10] = dl; st[11] = dr; st[12] = state; st[13] = stalled;
    for (int i = 0; i < 10; i++) st[14 + i] = (double)state_ticks[i];
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&cells_b);
    PyBuffer_Release(&points_b);
    PyBuffer_Release(&ints_b);
    PyBuffer_Release(&reals_b);
    PyBuffer_Release(&state_b);
    return result;
}

static PyMethodDef methods[] = {
    {"run", run, METH_VARARGS, "Step the maze robot plainly, tick by tick, until a tick (see the module source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_plainstep",
    "Compiled plain stepping of the tactile maze robot (sim_fallback/maze/sim.py).", -1, methods,
};

PyMODINIT_FUNC PyInit__plainstep(void) {
    PyObject *m = PyModule_Create(&module);
    if (m && (PyModule_AddIntConstant(m, "STATE_LEN", STATE_LEN) < 0 || PyModule_AddIntConstant(m, "INTS_LEN", INTS_LEN) < 0 ||
              PyModule_AddIntConstant(m, "REALS_LEN", REALS_LEN) < 0 || PyModule_AddIntConstant(m, "N_GROUPS", N_GROUPS) < 0)) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
