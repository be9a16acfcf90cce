/* qemu TCG plugin: guest instructions executed per translation block.
 * At exit prints one line per block that ran, "TB <start address in hex>
 * <instructions executed>", for cross/profile.py to attribute to the
 * functions of the binary (cross/insns.sh with PROFILE=1). */
#include <glib.h>
#include <stdio.h>
#include <qemu-plugin.h>

QEMU_PLUGIN_EXPORT int qemu_plugin_version = QEMU_PLUGIN_VERSION;

typedef struct {
    uint64_t pc;
    uint64_t insns;
    uint64_t runs;
} Block;

static GHashTable *blocks;
static GMutex lock;

static void on_exec(unsigned int cpu, void *data)
{
    Block *block = data;
    __atomic_fetch_add(&block->runs, 1, __ATOMIC_RELAXED);
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    uint64_t pc = qemu_plugin_tb_vaddr(tb);
    uint64_t insns = qemu_plugin_tb_n_insns(tb);
    /* A block retranslated with another length is another block. */
    uint64_t key = pc ^ (insns << 56);
    g_mutex_lock(&lock);
    Block *block = g_hash_table_lookup(blocks, (gconstpointer)key);
    if (!block) {
        block = g_new0(Block, 1);
        block->pc = pc;
        block->insns = insns;
        g_hash_table_insert(blocks, (gpointer)key, block);
    }
    g_mutex_unlock(&lock);
    qemu_plugin_register_vcpu_tb_exec_cb(tb, on_exec, QEMU_PLUGIN_CB_NO_REGS, block);
}

static void print_block(gpointer key, gpointer value, gpointer data)
{
    Block *block = value;
    if (block->runs) {
        fprintf(stderr, "TB %" PRIx64 " %" PRIu64 "\n", block->pc, block->insns * block->runs);
    }
}

static void at_exit(qemu_plugin_id_t id, void *data)
{
    g_hash_table_foreach(blocks, print_block, NULL);
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                           int argc, char **argv)
{
    blocks = g_hash_table_new(NULL, NULL);
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_atexit_cb(id, at_exit, NULL);
    return 0;
}
