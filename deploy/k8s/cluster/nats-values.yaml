# Values for NATS's own Helm chart (nats-io/k8s, chart `nats` 1.x): a 3-node
# JetStream cluster, as a StatefulSet with a file-store volume per node. We do
# not write manifests for NATS itself.
#   helm repo add nats https://nats-io.github.io/k8s/helm/charts/
#   helm install nats nats/nats -f deploy/k8s/cluster/nats-values.yaml
# The objloc nodes reach it as nats://nats:4222 (the chart's client Service).
config:
  cluster:
    enabled: true
    replicas: 3          # the map bucket is created with 3 replicas (cluster_replicas = 3)
  jetstream:
    enabled: true
    fileStore:
      pvc:
        size: 10Gi       # the map: ~1 KB per keyframe record of a keyframe map, ~50 B per landmark tile record
  merge:
    # One cluster write is one journal message: an upload of N keyframes needs
    # ~N × 330 B (keyframe map) in one message. 8 MiB allows ~25 000 per upload.
    max_payload: << 8MB >>
podTemplate:
  topologySpreadConstraints:
    kubernetes.io/hostname:
      maxSkew: 1
      whenUnsatisfiable: DoNotSchedule
