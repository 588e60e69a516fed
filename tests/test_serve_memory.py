"""The C allocator's thresholds for the server (fgam.serve.memory)."""

import platform

from fgam.serve.memory import keep_freed_memory


def test_the_thresholds_are_set_where_the_c_library_is_glibc():
    # glibc takes both values (mallopt returns 1); elsewhere nothing is changed.
    assert keep_freed_memory() == (platform.libc_ver()[0] == "glibc")
    assert keep_freed_memory() == (platform.libc_ver()[0] == "glibc")  # and again
