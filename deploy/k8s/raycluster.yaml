# contact-factory on Kubernetes with the KubeRay operator (deploy/README.md, step 3b):
#   kubectl apply -f ~/factory-s3.yaml     # a filled-in copy of s3-secret.example.yaml
#   kubectl apply -f deploy/k8s/raycluster.yaml
# Replace <account> (the image registry) and BUCKET (the dataset home) first.
#
# KubeRay generates each Ray container's command (`ulimit -n 65536; ray start ... --block`),
# which also replaces the trainer image's ENTRYPOINT. The job service runs in a second container
# of the head pod, bound to the pod's loopback: reach it with `kubectl port-forward`.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: contact-factory
  labels:
    app.kubernetes.io/name: contact-factory
spec:
  # The Ray version inside the images (KubeRay adapts to it); check with
  #   docker run --rm --entrypoint python IMAGE -c 'import ray; print(ray.__version__)'
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 600
  headGroupSpec:
    rayStartParams:
      # The dashboard and job API stay inside the pod (`kubectl port-forward ... 8265`).
      dashboard-host: "127.0.0.1"
      # Shards run on the worker groups; the head keeps the GCS, the autoscaler and the service.
      num-cpus: "0"
    template:
      spec:
        volumes:
          # A driver on this node (the job service) talks to the raylet and the object store
          # through sockets under /tmp/ray and memory under /dev/shm, so both containers mount
          # the same two volumes. The names are the ones KubeRay uses itself: it then adds no
          # second volume, and its autoscaler container shares /tmp/ray as it expects.
          - name: ray-logs
            emptyDir: {}
          - name: shared-mem
            emptyDir:
              medium: Memory
              sizeLimit: 4Gi
        containers:
          # The Ray container must come first: KubeRay manages containers[0].
          - name: ray-head
            image: <account>.dkr.ecr.us-east-1.amazonaws.com/contact-factory:cpu
            ports:
              - containerPort: 6379
                name: gcs-server
              - containerPort: 8265
                name: dashboard
              - containerPort: 10001
                name: client
            env: &factory-env
              - name: FACTORY_HOME
                value: s3://BUCKET/factory
            envFrom: &s3-credentials
              # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION (and AWS_ENDPOINT_URL,
              # AWS_ALLOW_HTTP for MinIO and the like). Optional: on EKS an IAM role for the
              # service account (IRSA, Pod Identity) can provide the credentials instead.
              - secretRef:
                  name: factory-s3
                  optional: true
            resources:
              requests: {cpu: "2", memory: 8Gi}
              limits: {cpu: "2", memory: 8Gi}
            volumeMounts: &ray-mounts
              - name: ray-logs
                mountPath: /tmp/ray
              - name: shared-mem
                mountPath: /dev/shm
          - name: job-service
            image: <account>.dkr.ecr.us-east-1.amazonaws.com/contact-factory:cpu
            # Waits for the GCS (the containers start together), then serves on loopback:
            # `factory serve` refuses any other address unless FACTORY_API_TOKEN is set.
            command: ["/bin/bash", "-c"]
            args:
              - |
                until ray status --address "$RAY_ADDRESS" > /dev/null 2>&1; do sleep 2; done
                exec factory serve --host 127.0.0.1 --port 8000
            env:
              - name: FACTORY_HOME
                value: s3://BUCKET/factory
              # The GCS listens on the pod's address; the downward API gives it to this container.
              - name: POD_IP
                valueFrom:
                  fieldRef:
                    fieldPath: status.podIP
              - name: RAY_ADDRESS
                value: $(POD_IP):6379
            envFrom: *s3-credentials
            ports:
              - containerPort: 8000
                name: job-service
            # An exec probe: the kubelet's httpGet would dial the pod IP, where nothing listens.
            readinessProbe:
              exec:
                command: ["wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/healthz"]
              periodSeconds: 10
            resources:
              requests: {cpu: "1", memory: 2Gi}
              limits: {cpu: "1", memory: 2Gi}
            volumeMounts: *ray-mounts
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
      minReplicas: 0
      maxReplicas: 16
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: <account>.dkr.ecr.us-east-1.amazonaws.com/contact-factory:cpu
              env: *factory-env
              envFrom: *s3-credentials
              # One shard per CPU: KubeRay passes the CPU limit to `ray start --num-cpus`.
              resources:
                requests: {cpu: "8", memory: 16Gi}
                limits: {cpu: "8", memory: 16Gi}
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 2
      rayStartParams: {}
      template:
        spec:
          tolerations:
            - key: nvidia.com/gpu
              operator: Exists
              effect: NoSchedule
          containers:
            - name: ray-worker
              image: <account>.dkr.ecr.us-east-1.amazonaws.com/contact-factory:trainer
              env: *factory-env
              envFrom: *s3-credentials
              # KubeRay passes the GPU limit to `ray start --num-gpus`.
              resources:
                requests: {cpu: "3", memory: 12Gi, nvidia.com/gpu: 1}
                limits: {cpu: "3", memory: 12Gi, nvidia.com/gpu: 1}
