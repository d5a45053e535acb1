/* Progress bars for the long commands (see cli.h). */
#define _POSIX_C_SOURCE 200809L
#include "cli.h"
#include <signal.h>
#include <string.h>
#include <unistd.h>

/* the program's one stop flag (the library has no such state; a program may) */
static volatile sig_atomic_t cli_stop_flag;

static void cli_on_stop_signal(int sig)
{
    cli_stop_flag = 1;
    signal(sig, SIG_DFL);    /* the next one ends the program */
}

const volatile sig_atomic_t *cli_catch_stop(void)
{
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = cli_on_stop_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    return &cli_stop_flag;
}

static void fmt_seconds(char *buf, size_t cap, double s)
{
    if (!(s >= 0.0)) snprintf(buf, cap, "?");
    else if (s < 60.0) snprintf(buf, cap, "%.0fs", s);
    else if (s < 3600.0) snprintf(buf, cap, "%dm%02ds", (int)(s / 60.0), (int)s % 60);
    else snprintf(buf, cap, "%dh%02dm", (int)(s / 3600.0), (int)(s / 60.0) % 60);
}

void cli_progress_start(cli_progress *p, const char *label, double total, const char *unit)
{
    memset(p, 0, sizeof *p);
    p->label = label;
    p->unit = unit ? unit : "";
    p->total = total;
    p->t0 = p->last_print = now_seconds();
    p->tty = isatty(fileno(stderr));
    p->quiet_seconds = 10.0;
}

static void draw(cli_progress *p, double done, const char *note, int final)
{
    double now = now_seconds(), el = now - p->t0, rate = el > 0.0 ? done / el : 0.0;
    double eta = p->total > 0.0 && rate > 0.0 ? (p->total - done) / rate : -1.0;
    char e[16], t[16];
    fmt_seconds(e, sizeof e, eta);
    fmt_seconds(t, sizeof t, el);
    if (p->tty) {
        int width = 28, fill = p->total > 0.0 ? (int)(width * (done / p->total < 1.0 ? done / p->total : 1.0)) : 0, i;
        char bar[64];
        for (i = 0; i < width; i++) bar[i] = i < fill ? '#' : '.';
        bar[width] = 0;
        if (p->total > 0.0)
            fprintf(stderr, "\r%s [%s] %.0f/%.0f %s  %.3g %s/s  %s %s  %s\033[K", p->label, bar, done, p->total, p->unit, rate, p->unit,
                    final ? "took" : "ETA", final ? t : e, note ? note : "");
        else
            fprintf(stderr, "\r%s %.0f %s  %.3g %s/s  %s  %s\033[K", p->label, done, p->unit, rate, p->unit, t, note ? note : "");
        if (final) fputc('\n', stderr);
    } else {
        if (p->total > 0.0)
            fprintf(stderr, "%s: %.0f/%.0f %s (%.0f%%), %.3g %s/s, %s %s%s%s\n", p->label, done, p->total, p->unit, 100.0 * done / p->total,
                    rate, p->unit, final ? "took" : "ETA", final ? t : e, note ? ", " : "", note ? note : "");
        else
            fprintf(stderr, "%s: %.0f %s, %.3g %s/s, %s%s%s\n", p->label, done, p->unit, rate, p->unit, t, note ? ", " : "", note ? note : "");
    }
    fflush(stderr);
    p->last_print = now;
    p->printed = 1;
}

void cli_progress_update(cli_progress *p, double done, const char *note)
{
    double now = now_seconds();
    /* a terminal gets at most 10 redraws a second; a log a line every quiet_seconds */
    if (now - p->last_print < (p->tty ? 0.1 : p->quiet_seconds) && p->printed) return;
    if (!p->tty && !p->printed && now - p->t0 < p->quiet_seconds) return;
    draw(p, done, note, 0);
}

void cli_progress_end(cli_progress *p, double done, const char *note)
{
    if (p->done) return;
    p->done = 1;
    draw(p, done, note, 1);
}

int cli_log_write(void *user, const void *data, size_t size)
{
    FILE *f = (FILE *)user;
    if (fwrite(data, 1, size, f) != size) return 1;
    fflush(f);   /* a log read while the run goes on is complete up to its last line */
    return 0;
}
