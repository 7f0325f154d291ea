"""``python -m sb3_remaster.zoo {train,enjoy,...} [rl_zoo3 arguments]``: the zoo's scripts with ReMASTER."""

from sb3_remaster.zoo import main

if __name__ == "__main__":
    main()
