# expect: no 'nodes' list (expected a dora dataflow with 'nodes:')
node:
  - id: sim
