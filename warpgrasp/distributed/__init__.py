"""Scale-out on Ray: ``warpgrasp serve --ray`` (Ray Serve replicas of the service's app) and
``warpgrasp replay --ray`` (frames over a pool of Ray actors). Ray is an optional extra
(``pip install 'warpgrasp[ray]'``) and is imported only by these commands."""
