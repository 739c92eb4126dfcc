<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="CartPole"
  guid="{8c4e810f-3df3-4a00-8276-176fa3c9f9e0}"
  description="Inverted pendulum on a cart (point mass on a massless rod), optional viscous friction and end stops"
  generationTool="cartpole-hil"
  variableNamingConvention="structured"
  numberOfEventIndicators="2">

  <ModelExchange modelIdentifier="CartPole" canGetAndSetFMUstate="true" canSerializeFMUstate="true"
    completedIntegratorStepNotNeeded="true">
    <SourceFiles>
      <File name="fmi2_framework.c"/>
      <File name="cartpole.c"/>
    </SourceFiles>
  </ModelExchange>

  <CoSimulation modelIdentifier="CartPole" canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUstate="true" canSerializeFMUstate="true">
    <SourceFiles>
      <File name="fmi2_framework.c"/>
      <File name="cartpole.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="m/s2"><BaseUnit m="1" s="-2"/></Unit>
    <Unit name="rad"><BaseUnit rad="1"/></Unit>
    <Unit name="rad/s"><BaseUnit rad="1" s="-1"/></Unit>
    <Unit name="rad/s2"><BaseUnit rad="1" s="-2"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="N.s/m"><BaseUnit kg="1" s="-1"/></Unit>
    <Unit name="N.m.s/rad"><BaseUnit kg="1" m="2" s="-1" rad="-1"/></Unit>
    <Unit name="1"><BaseUnit/></Unit>
  </UnitDefinitions>

  <LogCategories>
    <Category name="logEvents" description="instantiation and end-stop events"/>
    <Category name="logStatusError" description="errors: invalid values, illegal call sequence"/>
  </LogCategories>

  <DefaultExperiment startTime="0" stopTime="5" stepSize="0.001"/>

  <ModelVariables>
    <!-- value reference = index - 1, the order of the ValueReference enum in c/model.h -->
    <!-- 1 --><ScalarVariable name="m_p" valueReference="0" causality="parameter" variability="fixed" initial="exact" description="pendulum (point) mass, must be > 0"><Real unit="kg" start="0.2"/></ScalarVariable>
    <!-- 2 --><ScalarVariable name="m_c" valueReference="1" causality="parameter" variability="fixed" initial="exact" description="cart mass, must be > 0"><Real unit="kg" start="1.0"/></ScalarVariable>
    <!-- 3 --><ScalarVariable name="l" valueReference="2" causality="parameter" variability="fixed" initial="exact" description="distance pivot to pendulum mass, must be > 0"><Real unit="m" start="1.0"/></ScalarVariable>
    <!-- 4 --><ScalarVariable name="g" valueReference="3" causality="parameter" variability="fixed" initial="exact" description="gravitational acceleration, must be >= 0"><Real unit="m/s2" start="9.81"/></ScalarVariable>
    <!-- 5 --><ScalarVariable name="b_cart" valueReference="4" causality="parameter" variability="fixed" initial="exact" description="viscous cart friction: force -b_cart*x_dot, must be >= 0"><Real unit="N.s/m" start="0.0"/></ScalarVariable>
    <!-- 6 --><ScalarVariable name="b_pivot" valueReference="5" causality="parameter" variability="fixed" initial="exact" description="viscous pivot friction: torque -b_pivot*phi_dot, must be >= 0"><Real unit="N.m.s/rad" start="0.0"/></ScalarVariable>
    <!-- 7 --><ScalarVariable name="max_step" valueReference="6" causality="parameter" variability="fixed" initial="exact" description="Co-Simulation: largest internal RK4 step, must be > 0 (1 ms keeps the state error near 1e-11 over 5 s)"><Real unit="s" start="1e-3"/></ScalarVariable>
    <!-- 8 --><ScalarVariable name="x0" valueReference="7" causality="parameter" variability="fixed" initial="exact" description="initial cart position (within the track if track_limit > 0)"><Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 9 --><ScalarVariable name="x_dot0" valueReference="8" causality="parameter" variability="fixed" initial="exact" description="initial cart velocity"><Real unit="m/s" start="0.0"/></ScalarVariable>
    <!-- 10 --><ScalarVariable name="phi0" valueReference="9" causality="parameter" variability="fixed" initial="exact" description="initial pendulum angle from the upward vertical"><Real unit="rad" start="0.0"/></ScalarVariable>
    <!-- 11 --><ScalarVariable name="phi_dot0" valueReference="10" causality="parameter" variability="fixed" initial="exact" description="initial pendulum angular velocity"><Real unit="rad/s" start="0.0"/></ScalarVariable>
    <!-- 12 --><ScalarVariable name="u" valueReference="11" causality="input" variability="continuous" description="control force on the cart along +x (finite)"><Real unit="N" start="0.0"/></ScalarVariable>
    <!-- 13 --><ScalarVariable name="d" valueReference="12" causality="input" variability="continuous" description="disturbance force on the cart along +x, added to u (finite)"><Real unit="N" start="0.0"/></ScalarVariable>
    <!-- 14 --><ScalarVariable name="x" valueReference="13" causality="output" variability="continuous" initial="calculated" description="cart position"><Real unit="m"/></ScalarVariable>
    <!-- 15 --><ScalarVariable name="x_dot" valueReference="14" causality="output" variability="continuous" initial="calculated" description="cart velocity"><Real unit="m/s"/></ScalarVariable>
    <!-- 16 --><ScalarVariable name="phi" valueReference="15" causality="output" variability="continuous" initial="calculated" description="pendulum angle from the upward vertical"><Real unit="rad"/></ScalarVariable>
    <!-- 17 --><ScalarVariable name="phi_dot" valueReference="16" causality="output" variability="continuous" initial="calculated" description="pendulum angular velocity"><Real unit="rad/s"/></ScalarVariable>
    <!-- 18 --><ScalarVariable name="der(x)" valueReference="17" causality="local" variability="continuous" initial="calculated" description="derivative of x"><Real unit="m/s" derivative="14"/></ScalarVariable>
    <!-- 19 --><ScalarVariable name="der(x_dot)" valueReference="18" causality="local" variability="continuous" initial="calculated" description="cart acceleration"><Real unit="m/s2" derivative="15"/></ScalarVariable>
    <!-- 20 --><ScalarVariable name="der(phi)" valueReference="19" causality="local" variability="continuous" initial="calculated" description="derivative of phi"><Real unit="rad/s" derivative="16"/></ScalarVariable>
    <!-- 21 --><ScalarVariable name="der(phi_dot)" valueReference="20" causality="local" variability="continuous" initial="calculated" description="pendulum angular acceleration"><Real unit="rad/s2" derivative="17"/></ScalarVariable>
    <!-- 22 --><ScalarVariable name="track_limit" valueReference="21" causality="parameter" variability="fixed" initial="exact" description="half-length of the track: end stops at x = +-track_limit; 0 = unlimited, must be >= 0"><Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 23 --><ScalarVariable name="at_stop" valueReference="22" causality="output" variability="discrete" initial="calculated" description="1 while the cart rests against an end stop, else 0"><Real unit="1"/></ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="14"/>
      <Unknown index="15"/>
      <Unknown index="16"/>
      <Unknown index="17"/>
      <Unknown index="23"/>
    </Outputs>
    <Derivatives>
      <Unknown index="18"/>
      <Unknown index="19"/>
      <Unknown index="20"/>
      <Unknown index="21"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="14"/>
      <Unknown index="15"/>
      <Unknown index="16"/>
      <Unknown index="17"/>
      <Unknown index="18"/>
      <Unknown index="19"/>
      <Unknown index="20"/>
      <Unknown index="21"/>
      <Unknown index="23"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
