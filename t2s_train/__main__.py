"""`python -m t2s_train …` = `t2s-train …`; the form torchrun takes: `torchrun --nproc_per_node 4 -m t2s_train diffusion …`."""

from .cli import main

if __name__ == "__main__":
    main()
