"""``python -m sb3_uambrl.enjoy [rl-zoo3 enjoy arguments]``, the same as ``sb3-uambrl-enjoy``.

rl-zoo3's ``enjoy`` with this project's algorithms registered and ``-f logs`` as the default
folder (see :mod:`sb3_uambrl.zoo`).
"""

from sb3_uambrl.zoo import enjoy_main

if __name__ == "__main__":
    enjoy_main()
