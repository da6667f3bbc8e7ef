This is not XML at all: <robot name="oops"> <link name="base"
  joint: { type: revolute, parent: base }  & < >
