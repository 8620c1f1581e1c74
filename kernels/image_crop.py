"""Square crops of rendered image stacks, resampled on the device (``decafsim.data.labels``, Sec. 3.1 inputs).

The device twin of ``decafsim.data.labels.crop_image(..., interpolation="bilinear")``: crop pixel (row
r, column c) of frame t shows image point u = (c + 0.5) / s_x + x1, v = (r + 0.5) / s_y + y1 of
that frame's box [x1, y1, x2, y2] (s = size / box side, float64 as the host); bilinear weights in
float32, a + (b - a) w per row then between the rows, rounded half up to uint8; pixels whose
point lies outside the image (and every pixel of an invalid box, all -1) are 0. The float32
steps may be contracted to fused multiply-adds, so a pixel can differ from the host's by 1.
"""

import warp as wp


@wp.kernel
def crop_bilinear_rgb(
    image: wp.array4d[wp.uint8],
    boxes: wp.array2d[wp.float64],
    size: int,
    crop_out: wp.array4d[wp.uint8],
):
    """image [T, H, W, 3], boxes [T, 4] (pixels), launch dim (T, size, size) -> crop_out [T, size, size, 3]."""
    t, r, c = wp.tid()
    x1 = boxes[t, 0]
    y1 = boxes[t, 1]
    x2 = boxes[t, 2]
    y2 = boxes[t, 3]
    H = image.shape[1]
    W = image.shape[2]
    valid = not (x1 == -1.0 and y1 == -1.0 and x2 == -1.0 and y2 == -1.0)
    u = (wp.float64(c) + wp.float64(0.5)) / (wp.float64(size) / (x2 - x1)) + x1
    v = (wp.float64(r) + wp.float64(0.5)) / (wp.float64(size) / (y2 - y1)) + y1
    half = wp.float64(0.5)
    inside = valid and u >= -half and u < wp.float64(W) - half and v >= -half and v < wp.float64(H) - half
    if not inside:
        for k in range(3):
            crop_out[t, r, c, k] = wp.uint8(0)
        return
    i0 = int(wp.floor(u))
    j0 = int(wp.floor(v))
    fu = wp.float32(u - wp.float64(i0))
    fv = wp.float32(v - wp.float64(j0))
    ia = wp.clamp(i0, 0, W - 1)
    ib = wp.clamp(i0 + 1, 0, W - 1)
    ja = wp.clamp(j0, 0, H - 1)
    jb = wp.clamp(j0 + 1, 0, H - 1)
    for k in range(3):
        a = wp.float32(image[t, ja, ia, k])
        top = a + (wp.float32(image[t, ja, ib, k]) - a) * fu
        b = wp.float32(image[t, jb, ia, k])
        bottom = b + (wp.float32(image[t, jb, ib, k]) - b) * fu
        value = top + (bottom - top) * fv + 0.5
        crop_out[t, r, c, k] = wp.uint8(wp.clamp(value, 0.0, 255.0))
