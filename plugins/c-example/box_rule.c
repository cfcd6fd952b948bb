/*
 * box_rule: a bedscan segmenter plugin in plain C11, written against bedscan_plugin.h only.
 *
 * The rule: the bay operator gives the expected inner box of the bed in W (axis-aligned,
 * `bed_min` / `bed_max`, z from the floor to the board tops) and the cab direction. Points
 * within `tolerance_m` of the box's floor are floor, of a vertical face (between floor and
 * top) that wall, near z = `ground_z` ground, ahead of the front face above the floor cab,
 * the rest other. It needs the truck parked where the box says (within the tolerance), and
 * is meant as a language-neutral example and baseline, not as a robust segmenter.
 *
 * Options (a JSON object): bed_min [x,y,z], bed_max [x,y,z], cab_toward ("-y", "+y", "-x",
 * "+x"), tolerance_m (default 0.05), ground_z (default 0). Unknown keys are errors.
 *
 * Build: cc -std=c11 -shared -fPIC -O2 -I plugins/include -o libbedscan_box_rule.so box_rule.c
 */
#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "bedscan_plugin.h"

typedef struct {
    double bed_min[3], bed_max[3];
    int cab_axis;  /* 0 = x, 1 = y */
    int cab_sign;  /* +1 or -1 */
    double tolerance;
    double ground_z;
    char error[512];
} BoxRule;

static _Thread_local char create_error[512];

static void fail(char *buf, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, 512, fmt, ap);
    va_end(ap);
}

/* ---- A small JSON reader: just enough for an object of numbers, arrays and strings. ---- */

typedef struct {
    const char *p;
    char *err;
} Reader;

static void skip_ws(Reader *r) {
    while (isspace((unsigned char)*r->p)) r->p++;
}

static int expect(Reader *r, char c) {
    skip_ws(r);
    if (*r->p != c) {
        fail(r->err, "options: expected '%c' at \"%.20s\"", c, r->p);
        return 0;
    }
    r->p++;
    return 1;
}

/* Reads a JSON string without escapes into out (size n). */
static int read_string(Reader *r, char *out, size_t n) {
    if (!expect(r, '"')) return 0;
    size_t k = 0;
    while (*r->p && *r->p != '"') {
        if (*r->p == '\\' || k + 1 >= n) {
            fail(r->err, "options: unsupported or too long string");
            return 0;
        }
        out[k++] = *r->p++;
    }
    out[k] = 0;
    return expect(r, '"');
}

static int read_number(Reader *r, double *out, const char *key) {
    skip_ws(r);
    char *end;
    *out = strtod(r->p, &end);
    if (end == r->p || !isfinite(*out)) {
        fail(r->err, "option `%s`: expected a number", key);
        return 0;
    }
    r->p = end;
    return 1;
}

static int read_vec3(Reader *r, double out[3], const char *key) {
    skip_ws(r);
    if (*r->p != '[') {
        fail(r->err, "option `%s`: expected [x, y, z]", key);
        return 0;
    }
    r->p++;
    for (int k = 0; k < 3; k++) {
        if (k > 0 && !expect(r, ',')) return 0;
        if (!read_number(r, &out[k], key)) return 0;
    }
    skip_ws(r);
    if (*r->p != ']') {
        fail(r->err, "option `%s`: expected exactly three numbers [x, y, z]", key);
        return 0;
    }
    r->p++;
    return 1;
}

static int parse_options(const char *json, BoxRule *b, char *err) {
    Reader r = {json, err};
    int have_min = 0, have_max = 0, have_cab = 0;
    b->tolerance = 0.05;
    b->ground_z = 0.0;
    if (!expect(&r, '{')) return 0;
    skip_ws(&r);
    if (*r.p == '}') {
        r.p++;
    } else {
        for (;;) {
            char key[64];
            if (!read_string(&r, key, sizeof key) || !expect(&r, ':')) return 0;
            if (strcmp(key, "bed_min") == 0) {
                if (!read_vec3(&r, b->bed_min, key)) return 0;
                have_min = 1;
            } else if (strcmp(key, "bed_max") == 0) {
                if (!read_vec3(&r, b->bed_max, key)) return 0;
                have_max = 1;
            } else if (strcmp(key, "tolerance_m") == 0) {
                if (!read_number(&r, &b->tolerance, key)) return 0;
            } else if (strcmp(key, "ground_z") == 0) {
                if (!read_number(&r, &b->ground_z, key)) return 0;
            } else if (strcmp(key, "cab_toward") == 0) {
                char v[8];
                if (!read_string(&r, v, sizeof v)) return 0;
                if ((v[0] != '+' && v[0] != '-') || (v[1] != 'x' && v[1] != 'y') || v[2]) {
                    fail(err, "option `cab_toward`: `%s` is not one of -y, +y, -x, +x", v);
                    return 0;
                }
                b->cab_sign = v[0] == '+' ? 1 : -1;
                b->cab_axis = v[1] == 'x' ? 0 : 1;
                have_cab = 1;
            } else {
                fail(err, "options: unknown option `%s` (known: bed_min, bed_max, cab_toward, tolerance_m, ground_z)", key);
                return 0;
            }
            skip_ws(&r);
            if (*r.p == ',') {
                r.p++;
                continue;
            }
            if (!expect(&r, '}')) return 0;
            break;
        }
    }
    skip_ws(&r);
    if (*r.p) {
        fail(err, "options: trailing characters after the object");
        return 0;
    }
    if (!have_min || !have_max || !have_cab) {
        fail(err, "options: `bed_min`, `bed_max` and `cab_toward` are required");
        return 0;
    }
    for (int k = 0; k < 3; k++) {
        if (!(b->bed_min[k] < b->bed_max[k])) {
            fail(err, "options `bed_min`/`bed_max`: axis %d is empty or reversed", k);
            return 0;
        }
    }
    if (!(b->tolerance > 0.0)) {
        fail(err, "option `tolerance_m`: must be positive");
        return 0;
    }
    return 1;
}

/* ---- The plugin ---- */

static void *create(const char *params_json) {
    BoxRule *b = calloc(1, sizeof *b);
    if (b == NULL) {
        fail(create_error, "out of memory");
        return NULL;
    }
    if (!parse_options(params_json, b, create_error)) {
        free(b);
        return NULL;
    }
    return b;
}

static uint8_t classify(const BoxRule *b, double p[3]) {
    const double t = b->tolerance;
    const double *lo = b->bed_min, *hi = b->bed_max;
    int inside_xy = p[0] > lo[0] - t && p[0] < hi[0] + t && p[1] > lo[1] - t && p[1] < hi[1] + t;
    double height = p[2] - lo[2];
    if (inside_xy && fabs(height) < t) {
        int clear = p[0] > lo[0] + t && p[0] < hi[0] - t && p[1] > lo[1] + t && p[1] < hi[1] - t;
        return clear ? BEDSCAN_LABEL_BED_FLOOR : BEDSCAN_LABEL_OTHER;
    }
    if (inside_xy && height >= t && p[2] < hi[2] + t) {
        /* The nearest vertical face within the tolerance. */
        int axis = -1, side = 0;
        double best = t;
        for (int k = 0; k < 2; k++) {
            if (fabs(p[k] - lo[k]) < best) { best = fabs(p[k] - lo[k]); axis = k; side = -1; }
            if (fabs(p[k] - hi[k]) < best) { best = fabs(p[k] - hi[k]); axis = k; side = 1; }
        }
        if (axis == b->cab_axis) return side == b->cab_sign ? BEDSCAN_LABEL_WALL_FRONT : BEDSCAN_LABEL_WALL_REAR;
        if (axis >= 0) {
            /* left = z x forward: for forward +x that is +y, for forward +y it is -x. */
            int left_sign = b->cab_axis == 0 ? b->cab_sign : -b->cab_sign;
            return side == left_sign ? BEDSCAN_LABEL_WALL_LEFT : BEDSCAN_LABEL_WALL_RIGHT;
        }
    }
    if (fabs(p[2] - b->ground_z) < t) return BEDSCAN_LABEL_GROUND;
    int other = 1 - b->cab_axis;
    double ahead = b->cab_sign > 0 ? p[b->cab_axis] - hi[b->cab_axis] : lo[b->cab_axis] - p[b->cab_axis];
    if (ahead > t && height > t && p[other] > lo[other] - 0.3 && p[other] < hi[other] + 0.3)
        return BEDSCAN_LABEL_CAB;
    return BEDSCAN_LABEL_OTHER;
}

static int32_t segment(void *instance, const BedscanCloud *cloud, BedscanSegmentation *out) {
    BoxRule *b = instance;
    if (cloud->struct_size < sizeof(BedscanCloud)) {
        fail(b->error, "the host's cloud struct is smaller than this plugin's header");
        return 1;
    }
    if (cloud->frame != BEDSCAN_FRAME_WORLD) {
        fail(b->error, "box_rule needs a cloud in frame W (frame code %u given)", (unsigned)cloud->frame);
        return 1;
    }
    uint64_t n = cloud->len;
    uint8_t *labels = malloc(n > 0 ? n : 1);
    if (labels == NULL) {
        fail(b->error, "out of memory for %llu labels", (unsigned long long)n);
        return 1;
    }
    for (uint64_t i = 0; i < n; i++) {
        if (cloud->label != NULL && cloud->label[i] == BEDSCAN_LABEL_NOISE) {
            labels[i] = BEDSCAN_LABEL_NOISE; /* keep an upstream outlier filter's verdict */
            continue;
        }
        double p[3] = {cloud->x[i], cloud->y[i], cloud->z[i]};
        labels[i] = classify(b, p);
    }
    out->labels = labels;
    out->label_count = n;
    return 0;
}

static void free_segmentation(void *instance, BedscanSegmentation *out) {
    (void)instance;
    free(out->labels);
    out->labels = NULL;
}

static void destroy(void *instance) { free(instance); }

static const char *last_error(void *instance) {
    const char *e = instance == NULL ? create_error : ((BoxRule *)instance)->error;
    return e[0] ? e : NULL;
}

static const BedscanPluginV1 DESCRIPTOR = {
    .abi_major = BEDSCAN_PLUGIN_ABI_MAJOR,
    .abi_minor = BEDSCAN_PLUGIN_ABI_MINOR,
    .struct_size = sizeof(BedscanPluginV1),
    .flags = 0,
    .name = "box_rule",
    .version = "1.0.0",
    .description = "an expected bed box in W and a tolerance band (C example)",
    .create = create,
    .segment = segment,
    .free_segmentation = free_segmentation,
    .destroy = destroy,
    .last_error = last_error,
};

const BedscanPluginV1 *bedscan_plugin_v1(void) { return &DESCRIPTOR; }
