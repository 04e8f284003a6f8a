/* Appends $APIT_EMBREE_CONFIG (e.g. "isa=sse4.2") to the configuration string of every Embree
 * device the process creates, so that the test suite can run with Embree limited to a lower
 * instruction set than the CPU's.
 *
 * Why a preloaded shim: neither Embree 3.13 (Mitsuba's) nor Embree 4.4 (embreex's) reads a
 * configuration file or an environment variable; their device takes its configuration only
 * from the string given to rtcNewDevice (kernels/common/device.cpp: the compile-time
 * EMBREE_CONFIG, then that string; State::parseFile exists but nothing calls it). embreex
 * passes NULL (embreex/rtcore.pyx, EmbreeDevice), Mitsuba "threads=N,user_threads=M"
 * (src/render/scene_embree.inl); neither lets a user add to it. Both reach rtcNewDevice
 * through the dynamic linker (embreex: rtcNewDevice of libembree4; Mitsuba: its namespaced
 * copy mitsuba::rtcNewDevice(const char*) of libembree3), so LD_PRELOAD can wrap them.
 *
 * Built and used by scripts/embree_isa.sh; see the README, "Running the tests on other CPUs".
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <link.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void *(*new_device_fn)(const char *);

struct lookup { const char *symbol; void *self; void *found; };

/* Python loads extension modules (and so the Embree libraries) with RTLD_LOCAL, where
 * dlsym(RTLD_NEXT, ...) does not look: search every loaded object but this one instead. */
static int find_in_object(struct dl_phdr_info *info, size_t size, void *data) {
    (void)size;
    struct lookup *l = data;
    if (!info->dlpi_name || !*info->dlpi_name)
        return 0;
    void *h = dlopen(info->dlpi_name, RTLD_LAZY | RTLD_NOLOAD);
    if (!h)
        return 0;
    void *sym = dlsym(h, l->symbol);
    dlclose(h);
    if (sym && sym != l->self) {
        l->found = sym;
        return 1;
    }
    return 0;
}

static void *with_extra_config(const char *symbol, void *self, const char *cfg) {
    struct lookup l = {symbol, self, NULL};
    dl_iterate_phdr(find_in_object, &l);
    new_device_fn real = (new_device_fn)l.found;
    if (!real) {
        fprintf(stderr, "embree_config: %s not found after the shim\n", symbol);
        abort();
    }
    const char *extra = getenv("APIT_EMBREE_CONFIG");
    if (!extra || !*extra)
        return real(cfg);
    char buf[1024];
    snprintf(buf, sizeof buf, "%s%s%s", cfg && *cfg ? cfg : "", cfg && *cfg ? "," : "", extra);
    if (getenv("APIT_EMBREE_CONFIG_VERBOSE"))
        fprintf(stderr, "embree_config: %s(\"%s\")\n", symbol, buf);
    void *device = real(buf);
    if (!device) {
        /* embreex and Mitsuba do not check for a failed device (they crash on it) */
        fprintf(stderr, "embree_config: Embree refused the configuration \"%s\" (an "
                        "instruction set this CPU lacks?); stopping\n", buf);
        exit(2);
    }
    return device;
}

/* embreex -> Embree 4 */
void *rtcNewDevice(const char *cfg) {
    return with_extra_config("rtcNewDevice", (void *)rtcNewDevice, cfg);
}

/* Mitsuba -> its Embree 3, built in namespace mitsuba: mitsuba::rtcNewDevice(const char*) */
void *_ZN7mitsuba12rtcNewDeviceEPKc(const char *cfg) {
    return with_extra_config("_ZN7mitsuba12rtcNewDeviceEPKc",
                             (void *)_ZN7mitsuba12rtcNewDeviceEPKc, cfg);
}
