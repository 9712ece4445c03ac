# A Ray cluster on AWS for contact-factory: `ray up deploy/ray/cluster.yaml` (deploy/README.md).
# Replace the placeholders first: <account> (the AWS account id), <ami-id> (an AMI with Docker
# and the NVIDIA driver, see the README) and BUCKET (the S3 bucket of the dataset home).
#
# Credentials: none in this file. Every node gets the instance profile contact-factory-node,
# whose role reads and writes the bucket and pulls from ECR; the head's role may also launch
# EC2 instances and pass that role to them (the autoscaler does). Containers run with
# --net=host, so the SDKs inside reach the instance metadata service for those credentials.
cluster_name: contact-factory

# Sum of the node types' max_workers below (8 CPU nodes + 2 GPU nodes).
max_workers: 10
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-east-1
  # g5 instances are not in every zone; the autoscaler tries these in order.
  availability_zone: us-east-1a,us-east-1b,us-east-1c,us-east-1d
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

# Every setup and start command below runs inside this container. The job service, the Ray
# processes and the planners share the CPU image; GPU nodes run the trainer image.
docker:
  image: <account>.dkr.ecr.us-east-1.amazonaws.com/contact-factory:cpu
  container_name: contact_factory
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    # The dataset home and the region the S3 client signs for (obstore reads AWS_REGION).
    - --env FACTORY_HOME=s3://BUCKET/factory
    - --env AWS_REGION=us-east-1

available_node_types:
  head:
    # Empty: CPUs and memory are detected from the instance type, so the head also runs shards.
    # On a large cluster set {"CPU": 0} to keep it for the GCS, the autoscaler and the service.
    resources: {}
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: <ami-id>
      IamInstanceProfile:
        Arn: arn:aws:iam::<account>:instance-profile/contact-factory-node
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 100
  cpu_worker:
    min_workers: 0
    max_workers: 8
    resources: {}
    node_config:
      InstanceType: c6i.8xlarge
      ImageId: <ami-id>
      IamInstanceProfile:
        Arn: arn:aws:iam::<account>:instance-profile/contact-factory-node
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 100
      # Shards are retried and a job resumes from its staged shards, so spot capacity is safe:
      # InstanceMarketOptions: {MarketType: spot}
  gpu_worker:
    min_workers: 0
    max_workers: 2
    # GPU: 1 is detected from the instance type (one A10G).
    resources: {}
    node_config:
      InstanceType: g5.xlarge
      ImageId: <ami-id>
      IamInstanceProfile:
        Arn: arn:aws:iam::<account>:instance-profile/contact-factory-node
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 150
    docker:
      worker_image: <account>.dkr.ecr.us-east-1.amazonaws.com/contact-factory:trainer
      worker_run_options:
        # Ray starts the container as `docker run ... <image> bash`; the trainer image's
        # ENTRYPOINT ["trainer"] would turn that into `trainer bash`.
        - --entrypoint=
        - --gpus all

head_node_type: head

file_mounts: {}
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: []
rsync_filter: []

# On the host, before Docker starts the container: log in to ECR with the instance profile.
initialization_commands:
  - aws ecr get-login-password --region us-east-1 | docker login --username AWS --password-stdin <account>.dkr.ecr.us-east-1.amazonaws.com

# The images hold everything; nothing to install on the nodes.
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

# The job service runs on the head next to Ray, bound to loopback (`factory serve` refuses any
# other address unless $FACTORY_API_TOKEN is set); reach it with
#   ray attach deploy/ray/cluster.yaml -p 8000
# It is stopped before Ray (its driver would lose the cluster) and started after it.
head_start_ray_commands:
  - if [ -f ~/factory-serve.pid ]; then kill "$(cat ~/factory-serve.pid)" 2>/dev/null || true; fi
  - ray stop
  - ulimit -n 65536; ray start --head --port=6379 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml
  - RAY_ADDRESS=auto nohup factory serve --host 127.0.0.1 --port 8000 > ~/factory-serve.log 2>&1 & echo $! > ~/factory-serve.pid

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379
