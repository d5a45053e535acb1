/* What the shapeflow command families share (tools/shapeflow.c is the dispatcher and holds the
   library's implementation; each family is a file of its own). */
#ifndef SHAPEFLOW_CLI_H
#define SHAPEFLOW_CLI_H
#include "../shapeflow.h"
#include <stdio.h>

#define EXIT_OK 0
#define EXIT_FAILED 1
#define EXIT_USAGE 2

int usage_error(const char *fmt, const char *arg);   /* prints "shapeflow: ..." and returns EXIT_USAGE */
int fail_ctx(const sf_context *ctx);                 /* prints "shapeflow: " and the context's message, returns EXIT_FAILED */
int is_help(const char *s);
int parse_count(const char *s);                      /* a positive integer up to 2^20, or -1 */
void json_string(FILE *f, const char *s);
double now_seconds(void);

/* Progress on long work, on stderr: a bar with rate and ETA redrawn in place when stderr is a
   terminal, else a plain line at most every `quiet_seconds` (and at the end). Never on stdout. */
typedef struct cli_progress {
    const char *label, *unit;
    double total;              /* 0: unknown */
    double t0, last_print;
    int tty, done, printed;
    double quiet_seconds;
} cli_progress;
void cli_progress_start(cli_progress *p, const char *label, double total, const char *unit);
void cli_progress_update(cli_progress *p, double done, const char *note);
void cli_progress_end(cli_progress *p, double done, const char *note);
/* An sf_write_fn into a FILE * (a training log), flushed after each write. */
int cli_log_write(void *user, const void *data, size_t size);

/* Ctrl-C and SIGTERM set the returned flag instead of ending the program, so a long command
   stops at its next boundary with its work saved or reported (a training run passes it to
   sf_trainer_options.stop); a second signal ends the program at once. */
const volatile sig_atomic_t *cli_catch_stop(void);

int cli_stack_images(sf_context *ctx, const sf_image *rows, int n, sf_image *out);   /* rows of one width, top to bottom */
int cmd_render(int argc, char **argv);
int cmd_plot(int argc, char **argv);
int cmd_flow_data(int argc, char **argv);
int cmd_flow_stats(int argc, char **argv);
int cmd_flow_attributes(int argc, char **argv);
int bench_dataset(int argc, char **argv);
int cmd_flow_train(int argc, char **argv);
int cmd_flow_info(int argc, char **argv);
int cmd_flow_eval(int argc, char **argv);
int cmd_deform(int argc, char **argv);
int cmd_flow_shape(int argc, char **argv);
int bench_deform(int argc, char **argv);
int cmd_match(int argc, char **argv);
int cmd_match_train(int argc, char **argv);
int cmd_match_export(int argc, char **argv);
int cmd_match_bench(int argc, char **argv);
/* shared by the match family (tools/cli_match.c) */
int match_file_exists(const char *path);
struct sf_thread_pool *match_attach_threads(sf_context *ctx, int threads);
int match_load_mesh(sf_context *ctx, const char *path, sf_mesh *m);   /* with normals */

/* The samples of one category and split of a flow dataset, every shard in memory (tools/cli_flow_train.c). */
#define FLOW_SET_MAX_SHARDS 4096
typedef struct flow_ref { int shard, index; } flow_ref;
typedef struct flow_set {
    int n_shards, n, res, category, types_seen;
    sf_ffd_basis basis;
    sf_cube cube;
    sf_flow_shard *shards;
    int shard_first[FLOW_SET_MAX_SHARDS];   /* first global sample index of each shard */
    flow_ref *sample;                        /* (n) the selected samples */
    int32_t *target_of;                      /* per shard sample: the sample whose occupancy is its deformed shape, or -1 */
} flow_set;
/* types: mask of input types kept; unaugmented_only; want_targets: keep only samples whose
   deformed shape's occupancy is in the shard (the synthesis target). 0 on failure (reported). */
int flow_set_load(sf_context *ctx, flow_set *s, const char *dir, const char *category, const char *split, int types,
                  int unaugmented_only, int want_targets);
void flow_set_free(flow_set *s);
int flow_set_sample(sf_context *ctx, const flow_set *s, const flow_ref *r, int synthesis, float *vox, float *intention,
                    float *target, float *scratch);
/* mean distance of sample q's evaluation points moved by chw (network layout; NULL: identity) to
   their true places, cube edges x 10^-2; -1 if the sample has none */
double flow_point_error(sf_context *ctx, const sf_flow_shard *sh, int q, sf_flow_field *field, const float *chw, float *moved);
int flow_parse_types(const char *s, int *mask);
int read_text_file(const char *path, char *buf, size_t cap);
/* data-parallel over MPI in build/shapeflow-mpi, nothing otherwise (tools/cli_mpi.c) */
void flow_mpi_attach(sf_context *ctx);
void flow_mpi_detach(sf_context *ctx);
#endif
