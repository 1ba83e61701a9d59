"""DepthBins: count, centres and bin index (the one definition of the bins)."""
import pytest
import torch

from iabev_plugin.structures.depth_bins import (DepthBins, depth_bins_to_centers,
                                                depth_to_bin_index,
                                                num_depth_bins)


def test_bin_edges():
    depth = torch.tensor([0.0, 1.99, 2.0, 2.49, 2.5, 30.2, 57.99, 58.0, 100.0])
    index, valid = depth_to_bin_index(depth, (2.0, 58.0, 0.5))
    assert valid.tolist() == [False, False, True, True, True, True, True, False, False]
    assert index[valid].tolist() == [0, 0, 1, 56, 111]


def test_bins_and_centers():
    centers = depth_bins_to_centers((2.0, 58.0, 0.5))
    assert num_depth_bins((2.0, 58.0, 0.5)) == 112 and centers.shape == (112,)
    assert centers[0].item() == 2.25 and centers[-1].item() == 57.75
    with pytest.raises(ValueError, match='integer'):
        num_depth_bins((2.0, 58.0, 0.3))


def test_depth_bins_type_validates_once_and_matches_the_functions():
    bins = DepthBins.of([2.0, 58.0, 0.5])
    assert DepthBins.of(bins) is bins and bins.count == 112
    torch.testing.assert_close(bins.centers(), depth_bins_to_centers(bins.as_tuple()))
    depth = torch.linspace(0.0, 60.0, 241)
    for got, ref in zip(bins.index(depth), depth_to_bin_index(depth)):
        torch.testing.assert_close(got, ref)
    # a depth at a bin centre maps to that bin
    index, valid = bins.index(bins.centers())
    assert valid.all() and index.tolist() == list(range(112))
    for bad in ([2.0, 58.0], [58.0, 2.0, 0.5], [2.0, 58.0, 0.0]):
        with pytest.raises(ValueError, match='depth_bins'):
            DepthBins.of(bad)
