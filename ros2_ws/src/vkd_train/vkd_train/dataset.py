"""Old import path of the dataset API, kept for users: the module is now :mod:`vkd_train.bags.dataset`."""
from vkd_train.bags.dataset import BagArrays, DatasetError, KDDataset, load, read_bag, read_observations

__all__ = ["BagArrays", "DatasetError", "KDDataset", "load", "read_bag", "read_observations"]
