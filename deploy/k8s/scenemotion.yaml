# A data-parallel job on Kubernetes: an indexed Job (one pod per rank, one GPU each, with
# its preprocessing workers in the same pod) and a headless Service through which pods find
# rank 0 (`<job>-0.<service>`). Create the token once:
#   kubectl create secret generic scenemotion-token --from-literal=token=$(head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n')
# then: kubectl apply -f deploy/k8s/scenemotion.yaml
apiVersion: v1
kind: ConfigMap
metadata:
  name: scenemotion-config
data:
  run.toml: |
    [run]
    job = "scenemotion-k8s"
    out = "/runs/paper"          # a ReadWriteMany volume: rank 0 writes checkpoints, all resume
    [data]
    train = ["/data/womd/training"]
    val = ["/data/womd/validation"]
    batch_scenes = 28
    sampling = "draws=0.25"
    source = "workers"
    workers = 4
    [backend]
    name = "wgpu"
    device_index = 0
    [metrics]
    addr = "0.0.0.0:19100"
    [distributed]
    bind_host = "0.0.0.0"
---
apiVersion: v1
kind: Service
metadata:
  name: scenemotion-peers
spec:
  clusterIP: None            # headless: a DNS record per pod
  selector:
    job-name: scenemotion
  ports:
    - name: store
      port: 29500
---
apiVersion: batch/v1
kind: Job
metadata:
  name: scenemotion
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 3            # a failed pod restarts; trainers resume from the last checkpoint
  # An evicted or preempted pod gets SIGTERM: its trainer finishes the step, the ranks agree,
  # rank 0 writes the checkpoint and every trainer exits with 75 ("stopped, resumable"). Those
  # pods are replaced without counting against backoffLimit, and the new ones resume.
  podFailurePolicy:
    rules:
      - action: Ignore
        onExitCodes: {containerName: trainer, operator: In, values: [75]}
      - action: Ignore
        onPodConditions: [{type: DisruptionTarget}]
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "19100"
        prometheus.io/path: /metrics
    spec:
      subdomain: scenemotion-peers
      restartPolicy: Never     # podFailurePolicy needs it; the Job replaces pods instead
      # Time for the step in flight, a validation in flight and the checkpoint after SIGTERM.
      terminationGracePeriodSeconds: 600
      containers:
        - name: trainer
          image: ghcr.io/scenemotion/scenemotion:0.1.0   # built by deploy/container/Dockerfile
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -e
              for w in 0 1 2 3; do
                RAYON_NUM_THREADS=1 scenemotion worker --config /config/run.toml --worker $w --workers 4 \
                  --from auto --metrics-addr 0.0.0.0:920$w &
              done
              exec scenemotion train --config /config/run.toml --resume auto
          env:
            - name: WORLD_SIZE
              value: "4"
            - name: MASTER_PORT
              value: "29500"
            - name: SCENEMOTION_HEADLESS_SERVICE
              value: scenemotion-peers
            - name: SCENEMOTION_JOB_TOKEN
              valueFrom:
                secretKeyRef: {name: scenemotion-token, key: token}
            - name: RAYON_NUM_THREADS
              value: "8"
          ports:
            - {name: metrics, containerPort: 19100}
            - {name: store, containerPort: 29500}
          resources:
            limits:
              nvidia.com/gpu: 1
              memory: 64Gi
          volumeMounts:
            - {name: config, mountPath: /config}
            - {name: shm, mountPath: /dev/shm}
            - {name: runs, mountPath: /runs}
            - {name: data, mountPath: /data, readOnly: true}
      volumes:
        - name: config
          configMap: {name: scenemotion-config}
        # iceoryx2's shared memory: each worker's publisher needs about
        # (1 loan + 1 subscriber x (2 queued + 2 borrowed)) x 24.5 MB for 28-scene batches,
        # so 4 workers need about 0.5 GB; give room.
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 4Gi}
        - name: runs
          persistentVolumeClaim: {claimName: scenemotion-runs}
        - name: data
          persistentVolumeClaim: {claimName: womd}
