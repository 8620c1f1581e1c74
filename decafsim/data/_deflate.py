"""Deflate streams for the files decafsim writes (dataset npz members, PNG pictures).

Intel ISA-L's deflate (pip ``isal``, in the ``data`` extra) when it is installed: the same stream
format as zlib at 4-9x its speed at level 1 on rendered images, depth and float coordinates
(docs/dataset.md); zlib otherwise. Readers never need isal. The bytes depend on the deflater (and,
for ISA-L, on how the input is split into calls); the inflated data do not.
"""

import zlib

try:
    from isal import isal_zlib as ISAL
except ImportError:
    ISAL = None

LEVEL = 1
"""Deflate level (zlib's and ISA-L's level 1: the fastest with full matching)."""


def compressobj(wbits: int, *, run_length: bool = False):
    """A compressor of level :data:`LEVEL`: ISA-L's when installed, else zlib's (with the Z_RLE
    strategy if ``run_length``). ``wbits``: -15 raw deflate (zip members), 15 zlib stream (PNG)."""
    if ISAL is not None:
        return ISAL.compressobj(LEVEL, ISAL.DEFLATED, wbits)
    return zlib.compressobj(LEVEL, zlib.DEFLATED, wbits, 8, zlib.Z_RLE if run_length else zlib.Z_DEFAULT_STRATEGY)
