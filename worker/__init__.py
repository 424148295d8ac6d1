"""The qshape worker: runs decompositions (the same code for `qshape decompose` and for jobs)."""
