/* A TFLite external delegate that claims no nodes: the interpreter runs every op on the CPU.
 *
 * The Coral's libedgetpu is loaded through exactly this plugin interface
 * (tensorflow/lite/delegates/external/external_delegate_interface.h, via load_delegate()), so the tests
 * can drive edge.runtime's EdgeTPU path end to end -- delegate loaded, handed to the Interpreter,
 * its Prepare called while the graph is built -- on a machine without a Coral. It counts what the
 * interpreter did with it, for the tests to read through ctypes.
 *
 * Build: cc -shared -fPIC -O2 -o libpassthrough_delegate.so passthrough_delegate.c
 */
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

/* TfLiteDelegate (tensorflow/lite/core/c/common.h), with room for fields newer runtimes append. */
typedef struct Delegate {
  void *data_;
  int (*Prepare)(void *context, struct Delegate *delegate);
  void *CopyFromBufferHandle;
  void *CopyToBufferHandle;
  void *FreeBufferHandle;
  int64_t flags;
  void *opaque_delegate_builder;
  char reserved[256];
} Delegate;

int edge_test_created = 0;
int edge_test_destroyed = 0;
int edge_test_prepared = 0;

static int prepare(void *context, Delegate *delegate) {
  (void)context;
  (void)delegate;
  edge_test_prepared++;
  return 0; /* kTfLiteOk, having replaced no node */
}

Delegate *tflite_plugin_create_delegate(char **keys, char **values, size_t count, void (*report_error)(const char *)) {
  (void)keys;
  (void)values;
  (void)count;
  Delegate *d = calloc(1, sizeof(Delegate));
  if (d == NULL) {
    report_error("passthrough delegate: out of memory");
    return NULL;
  }
  d->Prepare = prepare;
  edge_test_created++;
  return d;
}

void tflite_plugin_destroy_delegate(Delegate *d) {
  free(d);
  edge_test_destroyed++;
}
