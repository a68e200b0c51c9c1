import torch

# two cores are shared by the whole suite: one intra-op thread per test process keeps it predictable
torch.set_num_threads(1)

#: the files that take longest (CPU seconds on one core, about 15 to 120 each), longest first. ``--dist loadfile``
#: hands a worker whole files, and xdist's default order (the files with the most tests first) leaves these few-test,
#: long files for the end, where one of them decides the wall time; run first, the short files fill in behind them.
LONG_FILES = (
    "test_cli.py",
    "test_paper.py",
    "test_observation_spaces.py",
    "test_readme.py",
    "test_mujoco_jobs.py",
    "test_docs.py",
    "test_uambrl_sac.py",
    "test_learned_variance.py",
    "test_checkpoints.py",
    "test_driving_jobs.py",
    "test_exact_model.py",
    "test_paper_networks.py",
    "test_imitation.py",
    "test_footprint_crash.py",
    "test_wrappers.py",
    "test_mab_sac.py",
    "test_wheel.py",
)


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order below, not the one by number of tests
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable: each file's tests keep their order
