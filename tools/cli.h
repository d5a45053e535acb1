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

/* Ctrl-C and SIGTERM set the returned flag instead of ending the program, so a long command
   stops at its next boundary with its work saved or reported (a training run passes it to
   sf_trainer_options.stop); a second signal ends the program at once. */
const volatile sig_atomic_t *cli_catch_stop(void);

int cmd_render(int argc, char **argv);
int cmd_plot(int argc, char **argv);
int cmd_flow_data(int argc, char **argv);
int cmd_flow_stats(int argc, char **argv);
int cmd_flow_attributes(int argc, char **argv);
int bench_dataset(int argc, char **argv);
#endif
