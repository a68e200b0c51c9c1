"""``python -m sb3_uambrl.train [rl-zoo3 train arguments]``, the same as ``sb3-uambrl-train``.

rl-zoo3's ``train`` with this project's algorithms registered and its YAML files as the default
``-conf`` (see :mod:`sb3_uambrl.zoo`).
"""

from sb3_uambrl.zoo import train_main

if __name__ == "__main__":
    train_main()
