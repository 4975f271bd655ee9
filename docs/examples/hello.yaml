# docs/examples/hello.yaml
name: hello
steps:
  - id: greet
    use: message
    with: {text: Hello from microalign}
