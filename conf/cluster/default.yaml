# Module discovery (paper sec. 3.2.2, 4.3.1): pairwise soft-DTW divergence, Algorithm 1
method: divergence
gamma: 0.1
normalize: path
band: null
algorithm: algorithm1   # algorithm1 (paper) | average (scipy reference)
margin: 0.10            # the paper's 10 % over the largest same-group distance
threshold: null         # null: the rule above; a number: fixed; auto: best-silhouette cut (no labels)
reference: barycenter   # module reference trajectory: barycenter | medoid
barycenter_gamma: 0.1
barycenter_max_iter: 30
backend: local          # where the pairwise tiles run: local (this process) | dask
scheduler_address: null # backend=dask: tcp://host:8786; null starts a local Dask cluster
tile_size: 256          # series per side of a tile of the pairwise matrix
