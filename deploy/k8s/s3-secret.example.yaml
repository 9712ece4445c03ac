# The S3 credentials of the Ray pods and the job service (deploy/k8s/raycluster.yaml reads this
# Secret with envFrom). Copy it out of the repository before filling it in, so real keys are
# never committed:
#   cp deploy/k8s/s3-secret.example.yaml ~/factory-s3.yaml && $EDITOR ~/factory-s3.yaml
#   kubectl apply -f ~/factory-s3.yaml
# or create it directly:
#   kubectl create secret generic factory-s3 --from-literal=AWS_ACCESS_KEY_ID=... \
#     --from-literal=AWS_SECRET_ACCESS_KEY=... --from-literal=AWS_REGION=us-east-1
# On EKS with an IAM role for the pods' service account, skip it (the reference is optional).
apiVersion: v1
kind: Secret
metadata:
  name: factory-s3
type: Opaque
stringData:
  AWS_ACCESS_KEY_ID: REPLACE_ME
  AWS_SECRET_ACCESS_KEY: REPLACE_ME
  AWS_REGION: us-east-1
  # For an S3-compatible server (MinIO, Ceph RGW, R2) add its endpoint, and allow plain http
  # only for an endpoint without TLS:
  # AWS_ENDPOINT_URL: http://minio.minio.svc:9000
  # AWS_ALLOW_HTTP: "true"
