# expect: not valid YAML
nodes: [
  - id: : :
