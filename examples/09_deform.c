/* 09_deform: a game engine's view of the flow system. Deforming an asset by an intention is one
   call, sf_flow_deform: the model voxelizes the shape in its category cube, its network predicts
   a deformation flow for "more comfortable", and free-form deformation moves every vertex of the
   full-detail mesh. With a model file (shapeflow flow train makes one) it loads it; without, it
   trains a tiny F1-16 for a few seconds on chairs generated here (six shapes, their meshes only),
   which is enough to move a chair the right way, if far from well.
   Checks that the deformed chair is nearer to the true "more comfortable" chair than the input is
   (mean vertex distance: the procedural chairs share their topology), writes
   build/09_before.obj, build/09_after.obj and build/09_deform.png.
       cc -std=c99 -O2 examples/09_deform.c -lm -lpthread -o deform && ./deform [MODEL.safetensors] */
#define _POSIX_C_SOURCE 200809L   /* clock_gettime: the report's timings */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int fail(const sf_context *ctx) { fprintf(stderr, "09_deform: %s\n", ctx->message); return 1; }

/* a growing buffer behind the shard writer */
typedef struct membuf { unsigned char *p; size_t len, cap; } membuf;
static int mem_write(void *user, const void *data, size_t size)
{
    membuf *m = (membuf *)user;
    if (m->len + size > m->cap) {
        size_t c = m->cap ? m->cap * 2 : (size_t)1 << 20;
        unsigned char *p;
        while (c < m->len + size) c *= 2;
        if (!(p = (unsigned char *)realloc(m->p, c))) return 1;
        m->p = p;
        m->cap = c;
    }
    memcpy(m->p + m->len, data, size);
    m->len += size;
    return 0;
}

/* A few seconds of training: six chairs, their 50 pairs each as meshes, 60 Adam steps of 4. */
static int train_tiny(sf_context *ctx, sf_flow_model *m)
{
    sf_flow_data_options o;
    sf_flow_samples s;
    sf_flow_shard sh;
    sf_flownet_options no;
    sf_optimizer opt;
    sf_adam_options ao;
    sf_tape t;
    membuf buf = {NULL, 0, 0};
    int id, step, sv[5], si[2], sf3[5], ok = 1;
    sf_tensor *vox, *intent, *target;
    memset(&o, 0, sizeof o);
    memset(&s, 0, sizeof s);
    o.res = 16; o.types = 1 << SF_FLOW_DATA_MESH; o.n_shapes = 8; o.seed = 1; o.n_points = 256; o.n_fit_points = 2048;
    for (id = 0; id < 8; id++)   /* the training shapes of an 8-shape dataset */
        if (sf_flow_split_of(o.seed, SF_SHAPE_CHAIR, o.n_shapes, id) == SF_FLOW_SPLIT_TRAIN &&
            sf_flow_samples_add_shape(ctx, &s, &o, SF_SHAPE_CHAIR, id) != SF_OK) return 0;
    /* through the shard format, whose reader gives samples as a network sees them */
    if (sf_flow_samples_write_to_func(ctx, &s, SF_FFD_BSPLINE, mem_write, &buf) != SF_OK ||
        sf_flow_shard_load_memory(ctx, buf.p, buf.len, "memory", &sh) != SF_OK) return 0;
    memset(&no, 0, sizeof no);
    no.he_init = 1; no.zero_output = 1;   /* starts at the identity (see the README) */
    if (sf_flow_model_init(ctx, m, SF_FLOW_F1_16, SF_SHAPE_CHAIR, SF_FFD_BSPLINE, &no) != SF_OK) return 0;
    memset(&ao, 0, sizeof ao);
    ao.lr = 5e-4f; ao.beta1 = 0.5f; ao.beta2 = 0.999f;   /* the paper's Adam, a larger step */
    if (sf_optimizer_init_adam(ctx, &opt, &m->net.params, &ao) != SF_OK) return 0;
    sv[0] = 4; sv[1] = 1; sv[2] = sv[3] = sv[4] = 16;
    si[0] = 4; si[1] = SF_FLOW_ATTRIBUTES;
    memcpy(sf3, sv, sizeof sv); sf3[1] = 3;
    sf_tape_init(&t, ctx);
    printf("training a tiny F1-16 on %d chair pairs:", sh.n);
    for (step = 0; step < 60 && ok; step++) {
        sf_flownet_output out;
        sf_tensor *loss;
        int b;
        sf_tape_reset(&t);
        vox = sf_tape_tensor(&t, 5, sv);
        intent = sf_tape_tensor(&t, 2, si);
        target = sf_tape_tensor(&t, 5, sf3);
        for (b = 0; b < 4 && vox && intent && target; b++) {
            int i = (int)(((uint64_t)(step * 4 + b) * 2654435761u) % (uint64_t)sh.n);   /* a scrambled walk */
            if (sf_flow_shard_sample(ctx, &sh, i, vox->data + 4096 * b, intent->data + 5 * b, target->data + 3 * 4096 * b) != SF_OK) ok = 0;
        }
        /* the network learns its flow in voxels (m->flow_unit, a lattice spacing): a step of a few
           percent of the cube is then about one unit, a scale that suits Adam's steps */
        for (b = 0; b < 3 * 4096 * 4 && ok; b++) target->data[b] /= m->flow_unit;
        if (!ok || sf_flownet_forward(&t, &m->net, vox, intent, 1, &out) != SF_OK || !(loss = sf_flownet_loss(&t, &m->net, &out, target))) { ok = 0; break; }
        sf_params_clear_grad(&m->net.params);
        if (sf_backward(&t, loss) != SF_OK) { ok = 0; break; }
        sf_optimizer_step(&opt);
        if (step % 20 == 0) printf(" loss %.2e", loss->data[0]);
    }
    printf("\n");
    sf_tape_release(&t);
    sf_optimizer_release(&opt);
    sf_flow_shard_free(&sh);
    sf_flow_samples_free(&s);
    free(buf.p);
    return ok;
}

static double mean_vertex_distance(const sf_mesh *a, const sf_mesh *b)
{
    double s = 0;
    int i;
    for (i = 0; i < a->n_vertices; i++) {
        const float *p = a->positions + 3 * (size_t)i, *q = b->positions + 3 * (size_t)i;
        s += sqrt((double)(p[0] - q[0]) * (p[0] - q[0]) + (double)(p[1] - q[1]) * (p[1] - q[1]) + (double)(p[2] - q[2]) * (p[2] - q[2]));
    }
    return s / a->n_vertices;
}

int main(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_flow_model model;
    sf_shape_params base, at2, at3;
    sf_mesh chair = {0, 0, NULL, NULL, NULL, NULL}, truth = {0, 0, NULL, NULL, NULL, NULL}, before = {0, 0, NULL, NULL, NULL, NULL};
    sf_flow_deform_options o;
    sf_flow_deform_report rep;
    double e_before, e_after;
    int rc;
    if (argc > 1) { if (sf_flow_model_load(&ctx, argv[1], 0, &model) != SF_OK) return fail(&ctx); }
    else if (!train_tiny(&ctx, &model)) return fail(&ctx);
    if (model.category != SF_SHAPE_CHAIR) { fprintf(stderr, "09_deform: %s is a %s model; this example deforms a chair\n", argv[1], sf_shape_category_name(model.category)); return 1; }
    /* a chair no training saw (a test shape of the 8-shape dataset), and the same chair one step
       more comfortable: what a perfect model would make of it */
    if (sf_flow_base_shape(&ctx, 1, SF_SHAPE_CHAIR, 7, &base) != SF_OK) return fail(&ctx);
    sf_shape_at_level(&ctx, &base, sf_shape_attribute_from_name(SF_SHAPE_CHAIR, "comfortable"), 2, &at2);
    sf_shape_at_level(&ctx, &base, sf_shape_attribute_from_name(SF_SHAPE_CHAIR, "comfortable"), 3, &at3);
    if (sf_shape_build(&ctx, &at2, &chair, NULL) != SF_OK || sf_shape_build(&ctx, &at3, &truth, NULL) != SF_OK ||
        sf_mesh_copy(&ctx, &chair, &before) != SF_OK) return fail(&ctx);

    /* --- the whole system, as an engine would call it --------------------------------------- */
    memset(&o, 0, sizeof o);
    if (sf_flow_intention_parse(&ctx, model.category, "comfortable+", o.intention) != SF_OK) return fail(&ctx);
    if (sf_flow_deform(&ctx, &model, &chair, &o, &rep) != SF_OK) return fail(&ctx);
    /* ---------------------------------------------------------------------------------------- */

    e_before = mean_vertex_distance(&before, &truth);
    e_after = mean_vertex_distance(&chair, &truth);
    printf("deformed %d vertices in %.1f ms (network %.1f ms); largest move %.4f\n", chair.n_vertices,
           1e3 * (rep.seconds_voxelize + rep.seconds_network + rep.seconds_ffd), 1e3 * rep.seconds_network, rep.max_displacement);
    printf("mean distance to the true more-comfortable chair: %.4f before, %.4f after (cube edges)\n", e_before, e_after);
    rc = e_after < e_before ? 0 : 1;
    if (sf_mesh_save(&ctx, "build/09_before.obj", &before, NULL) != SF_OK || sf_mesh_save(&ctx, "build/09_after.obj", &chair, NULL) != SF_OK) rc = fail(&ctx);
    {
        const sf_mesh *pair[2];
        sf_render_options ro;
        sf_image img;
        memset(&ro, 0, sizeof ro);
        memset(&img, 0, sizeof img);
        ro.width = 400; ro.height = 340; ro.frame = &model.cube;
        pair[0] = &before; pair[1] = &chair;
        if (sf_render_panels(&ctx, pair, 2, &ro, &img) != SF_OK || sf_image_save_png(&ctx, "build/09_deform.png", &img) != SF_OK) rc = fail(&ctx);
        sf_image_free(&img);
    }
    if (rc == 0) printf("ok: the deformed chair moved toward the target\n");
    else fprintf(stderr, "09_deform: the deformed chair is not nearer to the target\n");
    sf_mesh_free(&chair); sf_mesh_free(&truth); sf_mesh_free(&before);
    sf_flow_model_free(&model);
    sf_context_release(&ctx);
    return rc;
}
