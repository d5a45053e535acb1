/* shapeflow_web: the header compiled to WebAssembly for the teaching page (index.html beside it).
   The page hands it model files as bytes and asks for pictures as RGBA pixels; nothing here
   touches a file. State lives in one struct the page holds a pointer to (the library has no
   global state; neither does this). Built by tools/build_wasm.sh:
       clang --target=wasm32-wasi --sysroot=/usr -O2 -mexec-model=reactor -D_WASI_EMULATED_SIGNAL \
             examples/web/shapeflow_web.c -lm -lwasi-emulated-signal -o shapeflow.wasm
   Every function returns 0 (or a pointer) on success and a negative number (or NULL) on failure,
   with the reason in web_message(). */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"
#include <stdlib.h>
#include <string.h>

#define WEB_EXPORT(name) __attribute__((export_name(#name)))

typedef struct web_state {
    sf_context ctx;
    char message[256];
    /* flow tab */
    sf_flow_model flow;
    int have_flow;
    sf_mesh base, shape;          /* the generated shape and its deformed copy */
    sf_cube frame;                /* the pictures' frame: the base shape with room to grow */
    int category;
    /* match tab */
    sf_match_model match;
    int have_match;
    sf_body_template human;
    int have_human;
    sf_match_pair pair;
    int32_t *corr_xy, *corr_yx, *rigid;
    double error_net, error_rigid, seconds_match;
    /* pictures */
    sf_image rgb;
    unsigned char *rgba;
    size_t rgba_cap;
} web_state;

static int web_fail(web_state *w)
{
    snprintf(w->message, sizeof w->message, "%s", w->ctx.message[0] ? w->ctx.message : "failed");
    return -1;
}

WEB_EXPORT(web_create) web_state *web_create(void)
{
    web_state *w = (web_state *)calloc(1, sizeof *w);
    return w;
}

WEB_EXPORT(web_alloc) void *web_alloc(int bytes) { return bytes > 0 ? malloc((size_t)bytes) : NULL; }
WEB_EXPORT(web_free) void web_free(void *p) { free(p); }
WEB_EXPORT(web_message) const char *web_message(web_state *w) { return w->message; }

/* --- flow tab -------------------------------------------------------------------------------- */

/* A flow model file (shapeflow flow train; float16 or float32) from memory. */
WEB_EXPORT(web_flow_load) int web_flow_load(web_state *w, const void *bytes, int size)
{
    if (w->have_flow) sf_flow_model_free(&w->flow);
    w->have_flow = 0;
    if (sf_flow_model_load_memory(&w->ctx, bytes, (size_t)size, "flow model", 0, &w->flow) != SF_OK) return web_fail(w);
    w->have_flow = 1;
    w->category = w->flow.category;
    return 0;
}

/* Shape `id` of the model's category (dataset seed 1, as flow data makes it). */
WEB_EXPORT(web_flow_shape) int web_flow_shape(web_state *w, int id)
{
    sf_shape_params p;
    if (!w->have_flow) { snprintf(w->message, sizeof w->message, "no flow model loaded"); return -1; }
    if (sf_flow_base_shape(&w->ctx, 1, w->category, id, &p) != SF_OK || sf_shape_build(&w->ctx, &p, &w->base, NULL) != SF_OK)
        return web_fail(w);
    sf_mesh_free(&w->shape);
    if (sf_mesh_copy(&w->ctx, &w->base, &w->shape) != SF_OK ||
        sf_shape_cube(&w->ctx, w->base.positions, w->base.n_vertices, 0.15f, &w->frame) != SF_OK) return web_fail(w);
    return w->base.n_vertices;
}

/* The base shape deformed by the sliders: steps[a] in -3..3 steps of attribute a ("less" when
   negative), the attributes applied one after the other, in order. */
WEB_EXPORT(web_flow_deform) int web_flow_deform(web_state *w, const int *steps)
{
    int a, k;
    sf_mesh_free(&w->shape);
    if (sf_mesh_copy(&w->ctx, &w->base, &w->shape) != SF_OK) return web_fail(w);
    for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
        sf_flow_deform_options o;
        int n = steps[a] < 0 ? -steps[a] : steps[a];
        if (n == 0) continue;
        if (n > 3) n = 3;
        memset(&o, 0, sizeof o);
        for (k = 0; k < SF_FLOW_ATTRIBUTES; k++) o.intention[k] = 0.5f;
        o.intention[a] = steps[a] > 0 ? 1.0f : 0.0f;
        o.steps = n;
        if (sf_flow_deform(&w->ctx, &w->flow, &w->shape, &o, NULL) != SF_OK) return web_fail(w);
    }
    return 0;
}

WEB_EXPORT(web_flow_attribute) const char *web_flow_attribute(web_state *w, int a)
{
    return w->have_flow ? sf_shape_attribute_name(w->category, a) : "";
}

/* FNV-1a over the deformed shape's vertex positions rounded to 1e-4 cube units: the page's test
   reads it to see that a slider changed the shape. */
WEB_EXPORT(web_flow_checksum) unsigned web_flow_checksum(web_state *w)
{
    unsigned h = 2166136261u;
    int i;
    for (i = 0; i < 3 * w->shape.n_vertices; i++) {
        long q = lroundf(w->shape.positions[i] * 1e4f);
        int b;
        for (b = 0; b < 4; b++) h = (h ^ (unsigned)((q >> (8 * b)) & 255)) * 16777619u;
    }
    return h;
}

/* --- pictures -------------------------------------------------------------------------------- */

/* The last picture as RGBA (for a canvas's ImageData): width * height * 4 bytes. */
static unsigned char *web_to_rgba(web_state *w)
{
    size_t n = (size_t)w->rgb.width * w->rgb.height, i;
    if (n * 4 > w->rgba_cap) {
        free(w->rgba);
        if (!(w->rgba = (unsigned char *)malloc(n * 4))) { w->rgba_cap = 0; snprintf(w->message, sizeof w->message, "out of memory"); return NULL; }
        w->rgba_cap = n * 4;
    }
    for (i = 0; i < n; i++) {
        memcpy(w->rgba + 4 * i, w->rgb.pixels + 3 * i, 3);
        w->rgba[4 * i + 3] = 255;
    }
    return w->rgba;
}

/* The deformed shape, drawn by the header's rasterizer, framed by the base shape's cube. */
WEB_EXPORT(web_flow_render) unsigned char *web_flow_render(web_state *w, int width, int height, float azimuth, float elevation)
{
    sf_render_options ro;
    memset(&ro, 0, sizeof ro);
    ro.width = width; ro.height = height;
    ro.azimuth = azimuth; ro.elevation = elevation; ro.exact_view = 1;
    ro.frame = &w->frame;
    sf_image_free(&w->rgb);
    if (sf_render(&w->ctx, &w->shape, &ro, &w->rgb) != SF_OK) { web_fail(w); return NULL; }
    return web_to_rgba(w);
}

/* --- match tab ------------------------------------------------------------------------------- */

WEB_EXPORT(web_match_load) int web_match_load(web_state *w, const void *bytes, int size)
{
    if (w->have_match) sf_match_model_free(&w->match);
    w->have_match = 0;
    if (sf_match_model_load_memory(&w->ctx, bytes, (size_t)size, "match model", 0, &w->match) != SF_OK) return web_fail(w);
    w->have_match = 1;
    return 0;
}

/* A test pair of generated humans (seed, n_vertices each; Y turned at random), matched by the
   network with `finetune` epochs of per-pair fine-tuning (0: none), and by the rigid baseline. */
WEB_EXPORT(web_match_run) int web_match_run(web_state *w, int seed, int n_vertices, int finetune)
{
    sf_match_pair_options po;
    sf_match_options o;
    sf_match_report rep;
    sf_match_eval e;
    sf_match_eval_options eo;
    sf_rigid_result rr;
    if (!w->have_match) { snprintf(w->message, sizeof w->message, "no match model loaded"); return -1; }
    if (!w->have_human) {
        if (sf_body_template_build(&w->ctx, SF_BODY_HUMAN, NULL, &w->human) != SF_OK) return web_fail(w);
        w->have_human = 1;
    }
    sf_match_pair_free(&w->pair);
    memset(&po, 0, sizeof po);
    po.n_vertices = n_vertices; po.split = SF_FLOW_SPLIT_TEST; po.seed = (uint64_t)seed; po.rotate = 1;
    if (sf_match_pair_generate(&w->ctx, &w->human, &po, 0, &w->pair) != SF_OK) return web_fail(w);
    free(w->corr_xy); free(w->corr_yx); free(w->rigid);
    w->corr_xy = (int32_t *)malloc(sizeof(int32_t) * (size_t)w->pair.x.n_vertices);
    w->rigid = (int32_t *)malloc(sizeof(int32_t) * (size_t)w->pair.x.n_vertices);
    w->corr_yx = (int32_t *)malloc(sizeof(int32_t) * (size_t)w->pair.y.n_vertices);
    if (!w->corr_xy || !w->corr_yx || !w->rigid) { snprintf(w->message, sizeof w->message, "out of memory"); return -1; }
    memset(&o, 0, sizeof o);
    o.finetune_epochs = finetune > 0 ? finetune : -1;
    if (sf_match(&w->ctx, &w->match, &w->pair.x, &w->pair.y, &o, w->corr_xy, w->corr_yx, &rep) != SF_OK) return web_fail(w);
    w->seconds_match = rep.seconds_prealign + rep.seconds_prepare + rep.seconds_finetune + rep.seconds_inference;
    memset(&eo, 0, sizeof eo);
    if (sf_match_evaluate(&w->ctx, &w->pair.x, &w->pair.y, w->corr_xy, w->pair.gt_xy, NULL, &eo, &e, NULL) != SF_OK) return web_fail(w);
    w->error_net = e.mean_error;
    if (sf_match_rigid(&w->ctx, &w->pair.x, &w->pair.y, NULL, &rr, w->rigid) != SF_OK ||
        sf_match_evaluate(&w->ctx, &w->pair.x, &w->pair.y, w->rigid, w->pair.gt_xy, NULL, &eo, &e, NULL) != SF_OK) return web_fail(w);
    w->error_rigid = e.mean_error;
    return 0;
}

WEB_EXPORT(web_match_error) double web_match_error(web_state *w, int rigid) { return rigid ? w->error_rigid : w->error_net; }
WEB_EXPORT(web_match_seconds) double web_match_seconds(web_state *w) { return w->seconds_match; }

/* X colored by position beside Y colored through the network's map (Y -> X). */
WEB_EXPORT(web_match_render) unsigned char *web_match_render(web_state *w, int panel_width, int height)
{
    sf_render_options ro;
    sf_mesh *x = &w->pair.x, *y = &w->pair.y;
    const sf_mesh *panels[1];
    sf_image a, b;
    int v, k, row;
    memset(&ro, 0, sizeof ro);
    memset(&a, 0, sizeof a); memset(&b, 0, sizeof b);
    ro.width = panel_width; ro.height = height; ro.azimuth = 20; ro.elevation = 12;
    if (!w->corr_yx || sf_mesh_color_by_xyz(&w->ctx, x, NULL) != SF_OK) { web_fail(w); return NULL; }
    if (!y->colors && !(y->colors = (unsigned char *)calloc((size_t)y->n_vertices, 4))) { snprintf(w->message, sizeof w->message, "out of memory"); return NULL; }
    for (v = 0; v < y->n_vertices; v++) {
        int s = w->corr_yx[v] >= 0 ? w->corr_yx[v] : 0;
        for (k = 0; k < 3; k++) y->colors[4 * v + k] = x->colors[4 * s + k];
        y->colors[4 * v + 3] = 255;
    }
    panels[0] = x;
    if (sf_render_panels(&w->ctx, panels, 1, &ro, &a) != SF_OK) { web_fail(w); return NULL; }
    panels[0] = y;
    if (sf_render_panels(&w->ctx, panels, 1, &ro, &b) != SF_OK) { sf_image_free(&a); web_fail(w); return NULL; }
    sf_image_free(&w->rgb);
    if (sf_image_alloc(&w->ctx, &w->rgb, 2 * panel_width, height, 3) != SF_OK) { sf_image_free(&a); sf_image_free(&b); web_fail(w); return NULL; }
    for (row = 0; row < height; row++) {
        memcpy(w->rgb.pixels + (size_t)row * 2 * panel_width * 3, a.pixels + (size_t)row * panel_width * 3, (size_t)panel_width * 3);
        memcpy(w->rgb.pixels + ((size_t)row * 2 * panel_width + panel_width) * 3, b.pixels + (size_t)row * panel_width * 3, (size_t)panel_width * 3);
    }
    sf_image_free(&a); sf_image_free(&b);
    return web_to_rgba(w);
}
