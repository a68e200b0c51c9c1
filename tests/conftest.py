import torch

# two cores are shared by the whole suite: one intra-op thread per test process keeps it predictable
torch.set_num_threads(1)
