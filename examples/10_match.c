/* 10_match: dense correspondence between two shapes in one call, sf_match, as an engine would
   transfer a rig, a texture or colors between two characters. Without arguments it generates a
   test pair of humans (two identities, two poses, each remeshed on its own to 2,500 vertices; Y's
   hands glued to its hips, the topological noise of scans; Y turned and moved at random), loads the
   shipped model (tools/models/match.safetensors) and matches with 20 epochs of per-pair fine-tuning
   (the fewest that let the two best orientations race: 30% of the epochs, at least 5).
   It prints the mean geodesic error next to the rigid baseline's (the exact ground truth comes with
   generated pairs) and checks that the network does better, then writes build/10_match.png (X
   colored by position, Y colored through the map) and build/10_corr.txt (one Y vertex a line).
   With X Y [MODEL] it matches those meshes instead.
       cc -std=c99 -O2 examples/10_match.c -lm -lpthread -o match && ./match [X Y [MODEL]] */
#define _POSIX_C_SOURCE 200809L   /* clock_gettime: the report's timings */
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int fail(const sf_context *ctx) { fprintf(stderr, "10_match: %s\n", ctx->message); return 1; }

/* X colored by its position, Y by the color of its partner through the map, side by side */
static sf_result transfer_picture(sf_context *ctx, sf_mesh *x, sf_mesh *y, const int32_t *corr_yx, const char *path)
{
    sf_render_options ro;
    sf_image a, b, out;
    sf_result r;
    int v, k, row;
    memset(&ro, 0, sizeof ro);
    memset(&a, 0, sizeof a); memset(&b, 0, sizeof b); memset(&out, 0, sizeof out);
    ro.width = 320; ro.height = 360; ro.azimuth = 20; ro.elevation = 12;
    if ((r = sf_mesh_color_by_xyz(ctx, x, NULL)) != SF_OK) return r;
    if (!y->colors && !(y->colors = (unsigned char *)calloc((size_t)y->n_vertices, 4))) return SF_ERR_NOMEM;
    for (v = 0; v < y->n_vertices; v++) {
        for (k = 0; k < 3; k++) y->colors[4 * v + k] = x->colors[4 * corr_yx[v] + k];
        y->colors[4 * v + 3] = 255;
    }
    if ((r = sf_render(ctx, x, &ro, &a)) == SF_OK && (r = sf_render(ctx, y, &ro, &b)) == SF_OK &&
        (r = sf_image_alloc(ctx, &out, a.width + b.width, a.height, 3)) == SF_OK) {
        for (row = 0; row < a.height; row++) {
            memcpy(out.pixels + (size_t)row * out.width * 3, a.pixels + (size_t)row * a.width * 3, (size_t)a.width * 3);
            memcpy(out.pixels + ((size_t)row * out.width + a.width) * 3, b.pixels + (size_t)row * b.width * 3, (size_t)b.width * 3);
        }
        r = sf_image_save_png(ctx, path, &out);
    }
    sf_image_free(&a); sf_image_free(&b); sf_image_free(&out);
    return r;
}

int main(int argc, char **argv)
{
    sf_context ctx;
    sf_thread_pool *pool = sf_thread_pool_create(2);
    const char *model_path = argc > 3 ? argv[3] : "tools/models/match.safetensors";
    sf_match_model model;
    sf_match_options o;
    sf_match_report rep;
    sf_match_pair pair;
    sf_body_template human;
    sf_mesh *x, *y;
    int32_t *corr, *corr_yx, *rigid = NULL;
    int generated = argc < 3, rc = 1;
    memset(&ctx, 0, sizeof ctx);
    sf_context_set_thread_pool(&ctx, pool);
    memset(&pair, 0, sizeof pair);
    memset(&human, 0, sizeof human);
    if (sf_match_model_load(&ctx, model_path, 0, &model) != SF_OK) return fail(&ctx);
    if (generated) {
        sf_match_pair_options po;
        memset(&po, 0, sizeof po);
        po.n_vertices = 2500; po.split = SF_FLOW_SPLIT_TEST; po.seed = 1; po.topo = 1; po.rotate = 1;   /* seed 1, as the test sets */
        printf("10_match: generating a human pair with topological noise and a rotated Y ...\n");
        if (sf_body_template_build(&ctx, SF_BODY_HUMAN, NULL, &human) != SF_OK ||
            sf_match_pair_generate(&ctx, &human, &po, 0, &pair) != SF_OK) return fail(&ctx);
        x = &pair.x; y = &pair.y;
    } else {
        x = &pair.x; y = &pair.y;
        if (sf_mesh_load(&ctx, argv[1], NULL, x, NULL) != SF_OK || sf_mesh_load(&ctx, argv[2], NULL, y, NULL) != SF_OK) return fail(&ctx);
    }
    corr = (int32_t *)malloc(sizeof(int32_t) * (size_t)x->n_vertices);
    corr_yx = (int32_t *)malloc(sizeof(int32_t) * (size_t)y->n_vertices);
    if (!corr || !corr_yx) return 1;
    /* the whole system: pre-alignment, patches, 20 epochs of fine-tuning, the read-out */
    memset(&o, 0, sizeof o);
    o.finetune_epochs = 20;
    if (sf_match(&ctx, &model, x, y, &o, corr, corr_yx, &rep) != SF_OK) return fail(&ctx);
    printf("10_match: %d -> %d vertices: aligned %.2f s, patches %.2f s, fine-tuned %.2f s (loss %.3f -> %.3f), read %.2f s\n",
           x->n_vertices, y->n_vertices, rep.seconds_prealign, rep.seconds_prepare, rep.seconds_finetune, rep.loss_before,
           rep.loss_after, rep.seconds_inference);
    if (sf_correspondence_save(&ctx, "build/10_corr.txt", corr, x->n_vertices) != SF_OK) return fail(&ctx);
    if (generated) {
        sf_match_eval e_net, e_rigid;
        sf_match_eval_options eo;
        sf_rigid_result rr;
        memset(&eo, 0, sizeof eo);
        eo.y_geodesic = &pair.y_clean;   /* distances on Y before the gluing, as the evaluation measures */
        rigid = (int32_t *)malloc(sizeof(int32_t) * (size_t)x->n_vertices);
        if (!rigid || sf_match_rigid(&ctx, x, y, NULL, &rr, rigid) != SF_OK ||
            sf_match_evaluate(&ctx, x, y, corr, pair.gt_xy, corr_yx, &eo, &e_net, NULL) != SF_OK ||
            sf_match_evaluate(&ctx, x, y, rigid, pair.gt_xy, NULL, &eo, &e_rigid, NULL) != SF_OK) return fail(&ctx);
        printf("10_match: mean geodesic error %.3f (rigid baseline %.3f), PCK AUC %.3f (%.3f), cycle error %.3f, x sqrt(area)\n",
               e_net.mean_error, e_rigid.mean_error, e_net.auc, e_rigid.auc, e_net.cycle_error);
        if (!(e_net.mean_error < e_rigid.mean_error)) { fprintf(stderr, "10_match: the network did not beat the rigid baseline\n"); goto done; }
    }
    if (transfer_picture(&ctx, x, y, corr_yx, "build/10_match.png") != SF_OK) return fail(&ctx);
    printf("10_match: wrote build/10_match.png and build/10_corr.txt\n");
    rc = 0;
done:
    free(corr); free(corr_yx); free(rigid);
    sf_match_pair_free(&pair);
    sf_body_template_free(&human);
    sf_match_model_free(&model);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}
