/*
 * A QEMU TCG plugin (plugin API v1, as in QEMU 7.2) that counts the guest instructions executed between two
 * marks the guest sets, for deterministic target-ISA cost figures (issue 14; see edge/runtime/target_isa.py).
 *
 * The guest marks a region with lseek(-1, MARK_START, 0) ... lseek(-1, MARK_STOP, 0): the syscall fails with
 * EBADF and changes nothing, and the plugin sees its number (62 on aarch64) and offset argument. At each stop
 * the plugin appends "region INSNS" to the file named by the plugin argument out=PATH; with tbs=1 it also
 * appends one "tb VADDR N_INSNS EXECS" line per translation block executed in the region, which the host maps
 * to the guest's loaded libraries and their symbols.
 *
 * Debian ships neither a plugin nor qemu-plugin.h, so the few API declarations are here, as in QEMU 7.2's
 * include/qemu/qemu-plugin.h. Only the guest thread (vCPU) that set the start mark is counted: a thread left
 * over from an earlier session, or a pool's spinning worker, would otherwise add a run-to-run varying amount.
 * That costs a callback per executed block instead of an inline add; the callers still pin inference to one
 * thread, since work a pool does on other threads would not be counted.
 * Build: gcc -shared -fPIC -O2 -o libinsn.so qemu_insn_plugin.c
 */
#include <inttypes.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef uint64_t qemu_plugin_id_t;
struct qemu_plugin_tb;
enum qemu_plugin_cb_flags { QEMU_PLUGIN_CB_NO_REGS, QEMU_PLUGIN_CB_R_REGS, QEMU_PLUGIN_CB_RW_REGS };
typedef void (*qemu_plugin_vcpu_udata_cb_t)(unsigned int vcpu_index, void *userdata);
typedef void (*qemu_plugin_udata_cb_t)(qemu_plugin_id_t id, void *userdata);
typedef void (*qemu_plugin_vcpu_tb_trans_cb_t)(qemu_plugin_id_t id, struct qemu_plugin_tb *tb);
typedef void (*qemu_plugin_vcpu_syscall_cb_t)(qemu_plugin_id_t id, unsigned int vcpu_index, int64_t num,
                                              uint64_t a1, uint64_t a2, uint64_t a3, uint64_t a4,
                                              uint64_t a5, uint64_t a6, uint64_t a7, uint64_t a8);
void qemu_plugin_register_vcpu_tb_trans_cb(qemu_plugin_id_t id, qemu_plugin_vcpu_tb_trans_cb_t cb);
void qemu_plugin_register_vcpu_tb_exec_cb(struct qemu_plugin_tb *tb, qemu_plugin_vcpu_udata_cb_t cb,
                                          enum qemu_plugin_cb_flags flags, void *userdata);
size_t qemu_plugin_tb_n_insns(const struct qemu_plugin_tb *tb);
uint64_t qemu_plugin_tb_vaddr(const struct qemu_plugin_tb *tb);
void qemu_plugin_register_vcpu_syscall_cb(qemu_plugin_id_t id, qemu_plugin_vcpu_syscall_cb_t cb);
void qemu_plugin_register_atexit_cb(qemu_plugin_id_t id, qemu_plugin_udata_cb_t cb, void *userdata);
void qemu_plugin_outs(const char *string);

__attribute__((visibility("default"))) int qemu_plugin_version = 1;

#define SYS_LSEEK_AARCH64 62
#define MARK_START 0x4544474500000001ULL /* "EDGE" + 1; keep in step with edge/runtime/target_isa.py */
#define MARK_STOP 0x4544474500000002ULL
#define BLOCK 4096

struct tb_count { uint64_t vaddr, n_insns, execs; };
struct tb_block { struct tb_block *next; size_t used; struct tb_count entry[BLOCK]; };

static uint64_t insns;            /* instructions of the marked vCPU since the start mark */
static int64_t marked_vcpu = -1;  /* the vCPU inside a region, or -1 */
static int count_tbs;
static FILE *out;
static struct tb_block *blocks;   /* one entry per translation (never moved: the inline adds point into it) */
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;

static void tb_exec(unsigned int vcpu, void *userdata)
{
    struct tb_count *c = userdata;
    if ((int64_t)vcpu != marked_vcpu)
        return;
    insns += c->n_insns;
    c->execs++;
}

static void tb_trans(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    pthread_mutex_lock(&lock);
    if (!blocks || blocks->used == BLOCK) {
        struct tb_block *b = calloc(1, sizeof *b);
        b->next = blocks;
        blocks = b;
    }
    struct tb_count *c = &blocks->entry[blocks->used++];
    pthread_mutex_unlock(&lock);
    c->vaddr = qemu_plugin_tb_vaddr(tb);
    c->n_insns = qemu_plugin_tb_n_insns(tb);
    qemu_plugin_register_vcpu_tb_exec_cb(tb, tb_exec, QEMU_PLUGIN_CB_NO_REGS, c);
}

static void syscall_cb(qemu_plugin_id_t id, unsigned int vcpu, int64_t num, uint64_t a1, uint64_t a2,
                       uint64_t a3, uint64_t a4, uint64_t a5, uint64_t a6, uint64_t a7, uint64_t a8)
{
    if (num != SYS_LSEEK_AARCH64 || a1 != UINT64_MAX || (a2 != MARK_START && a2 != MARK_STOP))
        return;
    if (a2 == MARK_START) {
        for (struct tb_block *b = blocks; b; b = b->next)
            for (size_t i = 0; i < b->used; i++)
                b->entry[i].execs = 0;
        insns = 0;
        marked_vcpu = vcpu;
        return;
    }
    if ((int64_t)vcpu != marked_vcpu)
        return;
    marked_vcpu = -1;
    fprintf(out, "region %" PRIu64 "\n", insns);
    for (struct tb_block *b = blocks; b && count_tbs; b = b->next)
        for (size_t i = 0; i < b->used; i++)
            if (b->entry[i].execs)
                fprintf(out, "tb %" PRIx64 " %" PRIu64 " %" PRIu64 "\n", b->entry[i].vaddr, b->entry[i].n_insns,
                        b->entry[i].execs);
    fflush(out);
}

static void at_exit(qemu_plugin_id_t id, void *userdata)
{
    if (out != stderr)
        fclose(out);
}

__attribute__((visibility("default"))) int qemu_plugin_install(qemu_plugin_id_t id, const void *info, int argc,
                                                               char **argv)
{
    out = stderr;
    for (int i = 0; i < argc; i++) {
        if (strncmp(argv[i], "out=", 4) == 0) {
            out = fopen(argv[i] + 4, "a");
            if (!out) {
                qemu_plugin_outs("qemu_insn_plugin: cannot open the out= file\n");
                return -1;
            }
        } else if (strcmp(argv[i], "tbs=1") == 0 || strcmp(argv[i], "tbs=on") == 0) {
            count_tbs = 1;
        } else {
            qemu_plugin_outs("qemu_insn_plugin: arguments are out=PATH and tbs=1\n");
            return -1;
        }
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, tb_trans);
    qemu_plugin_register_vcpu_syscall_cb(id, syscall_cb);
    qemu_plugin_register_atexit_cb(id, at_exit, NULL);
    return 0;
}
