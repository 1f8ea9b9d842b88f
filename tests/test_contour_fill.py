"""Filling planar contours (ipao.dicom.contours.fill_contours): a voxel centre on a contour
belongs to the structure, so contours traced through boundary pixels' centres (as rt-utils
writes them with OpenCV), and 1-2 point slivers of one- and two-pixel slices, give back their
mask; contours along pixel edges (ipao's own) are filled as before."""

import numpy as np

from ipao.dicom.contours import fill_contours, mask_contours


def test_polygon_through_boundary_centres_keeps_the_boundary():
    # a 3 x 4 block of pixels; the polygon through its boundary pixels' centres
    mask = np.zeros((8, 8), bool)
    mask[2:5, 1:5] = True
    poly = np.array([[2, 1], [4, 1], [4, 4], [2, 4]], float)
    assert np.array_equal(fill_contours([poly], mask.shape), mask)


def test_hole_traced_through_the_surrounding_pixels_keeps_them():
    # a ring: 5 x 5 outline minus the centre pixel; the hole contour runs through the ring's
    # inner pixels (OpenCV's convention), which stay in the structure
    mask = np.zeros((9, 9), bool)
    mask[2:7, 2:7] = True
    mask[4, 4] = False
    outer = np.array([[2, 2], [6, 2], [6, 6], [2, 6]], float)
    hole = np.array([[3, 4], [4, 3], [5, 4], [4, 5]], float)
    assert np.array_equal(fill_contours([outer, hole], mask.shape), mask)


def test_slivers_count_as_the_centres_they_pass_through():
    shape = (6, 6)
    two = fill_contours([], shape, lines=[np.array([[1.0, 2.0], [2.0, 2.0]])])
    one = fill_contours([], shape, lines=[np.array([[4.0, 4.0]])])
    off = fill_contours([], shape, lines=[np.array([[1.5, 2.5], [2.5, 2.5]])])
    assert np.argwhere(two).tolist() == [[1, 2], [2, 2]]
    assert np.argwhere(one).tolist() == [[4, 4]]
    assert not off.any()   # a sliver between centres covers nothing, as before


def test_pixel_edge_contours_fill_back_their_mask_exactly():
    rng = np.random.default_rng(5)
    for _ in range(20):
        mask = rng.random((12, 10)) < 0.45
        assert np.array_equal(fill_contours(mask_contours(mask), mask.shape), mask)
